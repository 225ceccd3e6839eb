"""mw_scenes: another Meta-World task from another camera, with GT under the furniture convention."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from pipeline.builtin import BuiltinError, generate
from pipeline.builtin.mw_scenes import policy_for
from pipeline.builtin.writer import GT_STORE

pytestmark = pytest.mark.integration


def test_reach_episode_has_gripper_arm_and_object_ids(tmp_path):
    root = generate(
        "mw_scenes", tmp_path / "ds", task="reach-v3", azimuth=-60, episodes=1, seed=1, progress=False
    )
    gt = zarr.open_group(str(root / GT_STORE), mode="r")
    masks = gt["masks"][:]
    names = gt.attrs["names"]
    assert names["1"] == "gripper" and names["2"] == "robot_arm"
    assert "tablelink" not in names.values() and "RetainingWall" not in names.values()
    present = set(np.unique(masks).tolist())
    assert {0, 1, 2} <= present  # background (table, floor), gripper and arm are all in view
    assert present <= {0, *(int(k) for k in names)}
    assert (masks == 0).mean() > 0.3  # the table is background, not an object


def test_unknown_task_names_the_problem(tmp_path):
    with pytest.raises(BuiltinError, match="no expert policy"):
        policy_for("make-coffee-v3")
    with pytest.raises(BuiltinError, match="no expert policy"):
        generate("mw_scenes", tmp_path / "ds", task="make-coffee-v3", episodes=1, progress=False)


def test_mixed_tasks_alternate_and_number_their_objects_apart(tmp_path):
    root = generate(
        "mw_scenes", tmp_path / "mix", task="reach-v3, push-v3", episodes=2, seed=1, progress=False
    )
    gt = zarr.open_group(str(root / GT_STORE), mode="r")
    names = gt.attrs["names"]
    ids = sorted(int(k) for k in names)
    assert ids == list(range(1, len(ids) + 1))  # one id per object, numbered on across the tasks
    assert len(ids) > 3 and names["1"] == "gripper" and names["2"] == "robot_arm"
    import pyarrow.parquet as pq

    assert pq.read_table(root / "meta" / "tasks.parquet").num_rows == 2  # both tasks in the one dataset


def test_empty_task_list_is_an_error(tmp_path):
    with pytest.raises(BuiltinError, match="task is empty"):
        generate("mw_scenes", tmp_path / "ds", task=" , ", episodes=1, progress=False)
