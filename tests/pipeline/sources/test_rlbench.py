"""RLBench's own layout, read without RLBench: pickles whose classes exist only while the fixture writes them."""

from __future__ import annotations

import importlib.util
import pickle

import numpy as np
import pytest
from fixtures_data import (
    RLB_CUP_HANDLE,
    RLB_DISTRACTOR_HANDLE,
    expected_frame,
    make_rlbench_task,
    rlb_gripper_open,
    rlb_handles,
    rlb_joints,
    rlb_pose,
)

from pipeline.sources import SourceError, make_source
from pipeline.sources.rlbench import RLBenchSource

FRAMES = 5


@pytest.fixture
def task(tmp_path):
    return make_rlbench_task(tmp_path / "pick_up_cup", variations=2, episodes=2, frames=FRAMES)


def test_rlbench_is_not_installed_and_its_classes_are_gone(task):
    assert importlib.util.find_spec("rlbench") is None
    with pytest.raises(ModuleNotFoundError):
        pickle.loads((task / "variation0" / "episodes" / "episode0" / "low_dim_obs.pkl").read_bytes())


def test_images_states_actions_text_and_masks(task):
    # a 'lerobot' registry entry (rlb_pickupcup's) pointed at an RLBench task folder reads it natively
    src = make_source(
        "lerobot",
        {
            "root": str(task),
            "camera_key": "observation.images.front",
            "action_key": "action",
            "state_key": "s",
        },
        "raise",
    )
    assert isinstance(src, RLBenchSource)
    ix = src.scan()
    assert [(e.index, e.length) for e in ix.episodes] == [(0, 5), (1, 5), (2, 5), (3, 5)]
    assert [e.task for e in ix.episodes] == ["pick up the red cup (variation 0)"] * 2 + [
        "pick up the red cup (variation 1)"
    ] * 2
    assert ix.state_dim == 8 and ix.action_dim == 8 and ix.image_shape == (32, 32, 3) and ix.has_ground_truth
    d = src.read(0, 4 * FRAMES)
    for row in range(4 * FRAMES):
        e, k = int(d["episode_index"][row]), int(d["frame_index"][row])
        np.testing.assert_array_equal(d["image"][row], expected_frame(e, k, (32, 32)))
        state = np.append(rlb_joints(e, k), rlb_gripper_open(k)).astype(np.float32)
        np.testing.assert_array_equal(d["state"][row], state)
        nk = min(k + 1, FRAMES - 1)  # the next step's joints + gripper; the last step holds
        np.testing.assert_array_equal(
            d["action"][row], np.append(rlb_joints(e, nk), rlb_gripper_open(nk)).astype(np.float32)
        )
        handles = rlb_handles(e, k, (32, 32))
        want = np.select([handles == RLB_CUP_HANDLE, handles == RLB_DISTRACTOR_HANDLE], [1, 2], 0)
        np.testing.assert_array_equal(d["gt_masks"][row], want)
    assert ix.ground_truth_names == {1: f"handle {RLB_CUP_HANDLE}", 2: f"handle {RLB_DISTRACTOR_HANDLE}"}
    np.testing.assert_allclose(d["timestamp"][:FRAMES], np.arange(FRAMES) / 20.0)


def test_other_camera_and_gripper_pose_action(task):
    src = RLBenchSource(task, camera="wrist", action="gripper_pose")
    d = src.read(5, 7)  # episode 1, frames 0 and 1
    np.testing.assert_array_equal(d["image"][1], 255 - expected_frame(1, 1, (32, 32)))
    np.testing.assert_array_equal(
        d["action"][0], np.append(rlb_pose(1, 1), rlb_gripper_open(1)).astype(np.float32)
    )
    assert src.scan().action_dim == 8


# ---- bad input ---------------------------------------------------------------------------------


def test_truncated_pickle_names_the_file(task):
    pkl = task / "variation1" / "episodes" / "episode0" / "low_dim_obs.pkl"
    pkl.write_bytes(pkl.read_bytes()[:100])
    with pytest.raises(
        SourceError, match=r"variation1/episodes/episode0/low_dim_obs\.pkl: RLBench demo.*truncated"
    ):
        RLBenchSource(task).scan()
    ix = RLBenchSource(task, on_error="skip").scan()
    assert [e.index for e in ix.episodes] == [0, 1, 3] and "variation1/episodes/episode0" in ix.skipped[0]


class Payload:  # a pickle whose class is not RLBench's must be refused, never imported
    def __reduce__(self):
        return (print, ("this must not run",))


def test_foreign_classes_are_refused(task, capsys):
    pkl = task / "variation0" / "episodes" / "episode1" / "low_dim_obs.pkl"
    pkl.write_bytes(pickle.dumps(Payload()))
    with pytest.raises(
        SourceError, match=r"episode1/low_dim_obs\.pkl: RLBench demo: refusing to load builtins\.print"
    ):
        RLBenchSource(task).scan()
    assert "must not run" not in capsys.readouterr().out


def test_missing_png_and_missing_camera(task):
    (task / "variation0" / "episodes" / "episode1" / "front_rgb" / "3.png").unlink()
    with pytest.raises(SourceError, match=r"episode1/front_rgb/3\.png: missing \(episode 1 frame 3 of 5\)"):
        RLBenchSource(task).scan()
    with pytest.raises(SourceError, match=r"overhead_rgb: missing; cameras in this episode: front, wrist"):
        RLBenchSource(task, camera="overhead").scan()


def test_not_an_rlbench_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no variation<N>/episodes/episode<M> folders"):
        RLBenchSource(tmp_path / "empty").scan()
