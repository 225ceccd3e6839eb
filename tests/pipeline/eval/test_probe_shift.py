"""eval-probe --shift: the bound slots followed under visual shifts, on paired expert frames."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from fixtures_data import FAST_STORE, register_builtin

from pipeline.builtin.errors import BuiltinError
from pipeline.eval.probe import NOT_VISIBLE, object_slots
from pipeline.eval.probe_shift import NONE, eval_probe_shifts, shift_rows, slot_geometry


def test_object_slots_by_hand():
    # 2 frames, 2x2 patch grid, 20x20 pixels; object 1 the top row, object 2 the bottom-left patch
    masks = np.zeros((2, 20, 20), np.uint8)
    masks[:, :10, :] = 1
    masks[0, 10:, :10] = 2  # object 2 is out of frame 1
    labels = np.zeros((2, 2, 2), np.int8)
    labels[:, 0, :] = 1
    labels[:, 1, 0] = 2
    assignment = np.array([[1, 0], [-1, 1]], np.int16)  # bound slot b holds describe slot assignment[t, b]
    out = object_slots(labels, assignment, 8, masks, [1, 2])
    assert out.tolist() == [[1, 0], [-1, NOT_VISIBLE]]


def test_shift_rows_by_hand():
    # 4 frames, 2 bound slots, objects 1 and 2: slot per frame (-1 none, -2 not visible)
    slots = {
        NONE: np.array([[0, 1], [0, 1], [0, -1], [0, NOT_VISIBLE]]),
        "texture": np.array([[0, 1], [1, 0], [-1, 1], [0, NOT_VISIBLE]]),
    }
    assignment = {
        NONE: np.array([[0, 1], [0, 1], [0, -1], [0, -1]]),
        "texture": np.array([[0, 1], [1, 0], [0, 1], [0, 1]]),
    }
    base, tex = shift_rows(slots, assignment, [1, 2])
    assert (base.shift, base.frames, base.presence_agrees) == (NONE, 4, 1.0)
    assert base.same_slot == {1: 1.0, 2: 1.0} and base.lost == {1: 0.0, 2: 0.0}
    assert tex.slots_present == 2.0 and base.slots_present == 1.5
    assert tex.presence_agrees == 6 / 8
    # object 1 is bound in all 4 unshifted frames: same slot in 2, another in 1, lost in 1
    assert tex.same_slot[1] == 0.5 and tex.lost[1] == 0.25
    # object 2 is bound in 2 unshifted frames (frames 0, 1): same slot in frame 0 only
    assert tex.same_slot[2] == 0.5 and tex.lost[2] == 0.0


def test_slot_geometry_by_hand():
    # 1 frame, 4x4 patch grid of 10 px; object 1 is the top-left 2x2 patches, the rest furniture
    masks = np.zeros((1, 40, 40), np.uint8)
    masks[0, :20, :20] = 1
    labels = np.zeros((1, 4, 4), np.int8)
    labels[0, :2, :2] = 1  # the object's segment
    labels[0, 3, :] = 2  # a segment on the furniture: 4 of the 12 furniture patches
    geom = slot_geometry(labels, np.array([[0, -1]], np.int16), 8, masks, [1])
    np.testing.assert_allclose(geom.centroid[0, 0], [1.0, 1.0])  # patch centres 0.5 and 1.5
    assert np.isnan(geom.centroid[0, 1]).all() and np.isnan(geom.area[0, 1])
    assert geom.area[0, 0] == 4
    assert geom.furniture_in_segments[0] == 4 / 12


def test_shift_rows_report_how_a_kept_slot_moved_and_grew():
    # the object keeps slot 0 in both frames; under texture the furniture joins its segment
    masks = np.zeros((2, 40, 40), np.uint8)
    masks[:, :20, :20] = 1
    base = np.zeros((2, 4, 4), np.int8)
    base[:, :2, :2] = 1
    grown = base.copy()
    grown[:, 2:, :2] = 1  # two more rows of furniture in the object's segment
    assignment = np.zeros((2, 1), np.int16)
    geometry = {
        NONE: slot_geometry(base, assignment, 8, masks, [1]),
        "texture": slot_geometry(grown, assignment, 8, masks, [1]),
    }
    slots = {NONE: np.zeros((2, 1), np.int64), "texture": np.zeros((2, 1), np.int64)}
    none, tex = shift_rows(slots, {NONE: assignment, "texture": assignment}, [1], geometry)
    assert none.moved == {1: 0.0} and none.area_ratio == {1: 1.0} and none.furniture_in_segments == 0
    assert tex.same_slot == {1: 1.0}
    assert tex.moved[1] == pytest.approx(1.0)  # centroid row 1 -> 2
    assert tex.area_ratio[1] == 2.0
    assert tex.furniture_in_segments == 4 / 12


def test_unknown_shift_is_refused_before_any_work():
    with pytest.raises(BuiltinError, match="unknown shift.*fog"):
        eval_probe_shifts("no_such_dataset", "fog")


@pytest.mark.integration
def test_expert_frames_through_the_store_online_walk(tmp_path, monkeypatch):
    """A real mw_hammer store (one demo, 56 px), the expert on one fresh scene: the unshifted row
    agrees with itself, every condition sees the same frames, and the CSV holds each object."""
    reg = register_builtin(
        tmp_path / "reg", "pshift_hammer", "mw_hammer", tmp_path / "ds", episodes=1, seed=0
    )
    monkeypatch.setenv("SOFT_DATASETS", str(reg))
    monkeypatch.setenv("MUJOCO_GL", "egl")
    lines: list[str] = []
    rows = eval_probe_shifts(
        "pshift_hammer",
        "texture,distractors",
        store=tmp_path / "store.zarr",
        scenes=1,
        every=40,
        overrides=[*FAST_STORE, "run.chunk_frames=32"],
        out_dir=tmp_path / "out",
        progress=False,
        echo=lines.append,
    )
    assert [r.shift for r in rows] == [NONE, "texture", "distractors"]
    frames = {r.frames for r in rows}
    assert len(frames) == 1 and frames.pop() >= 2
    base = rows[0]
    assert base.presence_agrees == 1.0
    assert set(base.lost.values()) == {0.0}
    assert all(v in (0.0, 1.0) for v in base.same_slot.values())  # 0: never bound unshifted
    with (tmp_path / "out" / "probe_shift.csv").open() as f:
        written = list(csv.DictReader(f))
    assert len(written) == 3 * len(base.same_slot)
    assert "same slot / lost" in "\n".join(lines) and "moved / area" in "\n".join(lines)
    assert base.moved and all(v == 0.0 or np.isnan(v) for v in base.moved.values())


@pytest.mark.integration
def test_expert_frames_pair_each_state_with_its_shifted_pictures():
    """The unshifted frames are the expert's own rollout; texture repaints them and leaves the
    ground truth alone; the camera moves the ground truth."""
    from pipeline.eval.bc_rollout import RolloutEnv, Scene
    from pipeline.eval.probe_shift import expert_frames

    scene = Scene(2000, 0)
    frames = expert_frames("sim_pickupcup", [scene], ["texture", "camera"], every=10, horizon=40)
    n = len(frames.images[NONE])
    assert n >= 2 and all(len(v) == n for v in (*frames.images.values(), *frames.masks.values()))
    env = RolloutEnv("sim_pickupcup", horizon=40)
    try:
        first = env.reset(scene)["observation.image"]
    finally:
        env.close()
    np.testing.assert_array_equal(frames.images[NONE][0], first)
    assert (frames.images["texture"] != frames.images[NONE]).any(axis=-1).mean() > 0.05
    np.testing.assert_array_equal(frames.masks["texture"], frames.masks[NONE])
    assert (frames.masks["camera"] != frames.masks[NONE]).mean() > 0.005
