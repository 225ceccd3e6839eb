"""robomimic-layout HDF5 files written by h5py to robomimic's documented layout: frames, vectors,
demo order, filters, episodes, segmentation ground truth, and the errors a bad file gets."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
from fixtures_data import expected_action, expected_frame, expected_state

from pipeline.sources import make_source
from pipeline.sources.base import SourceError

SIZE = (24, 32)


def seg_ids(demo: int, k: int) -> np.ndarray:
    """(H, W, 1) instance ids: left third 0 (arena), a band id 1 whose width follows the frame, the
    rest id 2 + demo % 2."""
    h, w = SIZE
    out = np.zeros((h, w, 1), np.int32)
    out[:, w // 3 :] = 2 + demo % 2
    out[:, w // 3 : w // 3 + 2 + k % 5] = 1
    return out


def write_robomimic(
    path: Path,
    lengths: dict[int, int],
    *,
    segmentation: bool = True,
    filters: dict[str, list[int]] | None = None,
    images: bool = True,
    problem: str | None = None,
    control_freq: int | None = 15,
) -> Path:
    """demo_<i> for i in `lengths` (written in the dict's order): frame k of demo i is
    expected_frame(i, k); actions expected_action(i, k); obs/eef_pos expected_state(i, k);
    obs/gripper (n, 1) = i + k / 100; states (n, 7) the state plus three zeros."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
        if control_freq:
            env_args["env_kwargs"]["control_freq"] = control_freq
        data.attrs["env_args"] = json.dumps(env_args)
        if problem:
            data.attrs["problem_info"] = json.dumps({"language_instruction": problem})
        for i, n in lengths.items():
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = n
            demo["actions"] = np.stack([expected_action(i, k) for k in range(n)])
            eef = np.stack([expected_state(i, k) for k in range(n)])
            grip = np.array([[i + k / 100] for k in range(n)], np.float64)
            demo["states"] = np.concatenate([eef, grip, np.zeros((n, 3))], axis=1)
            demo["rewards"] = np.zeros(n)
            demo["dones"] = np.zeros(n, np.int64)
            obs = demo.create_group("obs")
            obs["eef_pos"] = eef
            obs["gripper"] = grip
            if images:
                obs["agentview_image"] = np.stack([expected_frame(i, k, SIZE) for k in range(n)])
            if segmentation:
                obs["agentview_segmentation_instance"] = np.stack([seg_ids(i, k) for k in range(n)])
        if filters:
            mask = f.create_group("mask")
            for name, demos in filters.items():
                mask[name] = np.array([f"demo_{i}" for i in demos], dtype="S")
    return path


def source(path: Path, **opts):
    return make_source("hdf5", {"path": str(path), "state_key": ["obs/eef_pos", "obs/gripper"], **opts})


def test_frames_vectors_and_numeric_demo_order(tmp_path):
    """Demos written as 10, 2, 1 come in robomimic's numeric order 1, 2, 10 (not '1', '10', '2')."""
    path = write_robomimic(tmp_path / "d.hdf5", {10: 3, 2: 4, 1: 2})
    src = source(path)
    index = src.scan()
    assert [e.length for e in index.episodes] == [2, 4, 3]
    assert [e.index for e in index.episodes] == [0, 1, 2]
    assert index.fps == 15.0 and index.episodes[0].task == "Lift"
    assert (index.state_dim, index.action_dim) == (4, 4)
    out = src.read(0, index.n_frames)
    demos = [1] * 2 + [2] * 4 + [10] * 3
    ks = [0, 1, 0, 1, 2, 3, 0, 1, 2]
    np.testing.assert_array_equal(out["image"], [expected_frame(d, k, SIZE) for d, k in zip(demos, ks)])
    np.testing.assert_array_equal(out["action"], [expected_action(d, k) for d, k in zip(demos, ks)])
    want_state = [np.append(expected_state(d, k), d + k / 100) for d, k in zip(demos, ks)]
    np.testing.assert_allclose(out["state"], want_state, rtol=1e-6)
    np.testing.assert_array_equal(out["frame_index"], ks)
    np.testing.assert_allclose(out["timestamp"], np.array(ks) / 15.0)
    np.testing.assert_array_equal(out["gt_masks"], [seg_ids(d, k)[..., 0] for d, k in zip(demos, ks)])
    part = src.read(3, 7)  # across the second and third demo
    np.testing.assert_array_equal(part["image"], out["image"][3:7])
    assert index.ground_truth_names == {1: "instance 1", 2: "instance 2", 3: "instance 3"}


def test_filter_key_and_episodes_choose_demos(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 2, 1: 3, 2: 4, 3: 5}, filters={"valid": [1, 3]})
    assert [e.length for e in source(path, filter_key="valid").scan().episodes] == [3, 5]
    assert [e.index for e in source(path, episodes=2).scan().episodes] == [0, 1]
    assert [e.index for e in source(path, episodes=[3, 1]).scan().episodes] == [3, 1]
    with pytest.raises(SourceError, match=r"no filter mask/train; filters in this file: valid"):
        source(path, filter_key="train").scan()


def test_flip_vertical_turns_frames_and_masks(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 2})
    up = source(path).read(0, 2)
    flipped = source(path, flip_vertical=True).read(0, 2)
    np.testing.assert_array_equal(flipped["image"], up["image"][:, ::-1])
    np.testing.assert_array_equal(flipped["gt_masks"], up["gt_masks"][:, ::-1])


def test_a_directory_of_task_files_is_read_in_name_order_with_language(tmp_path):
    write_robomimic(tmp_path / "b_task.hdf5", {0: 2}, problem="put the bowl on the plate")
    write_robomimic(tmp_path / "a_task.hdf5", {0: 3, 1: 2}, problem="open the drawer")
    index = source(tmp_path).scan()
    assert [(e.index, e.length, e.task) for e in index.episodes] == [
        (0, 3, "open the drawer"),
        (1, 2, "open the drawer"),
        (2, 2, "put the bowl on the plate"),
    ]


def test_no_rate_in_the_file_falls_back_and_an_option_wins(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 2}, control_freq=None)
    assert source(path).scan().fps == 20.0
    assert source(path, fps=5).scan().fps == 5.0


def test_a_pickled_source_reads_in_another_process_copy(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 3})
    src = source(path)
    first = src.read(0, 3)
    copy = pickle.loads(pickle.dumps(src))
    np.testing.assert_array_equal(copy.read(0, 3)["image"], first["image"])


def test_a_truncated_file_names_the_file(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 4, 1: 4})
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(SourceError, match=r"d\.hdf5: unreadable HDF5 file, truncated or corrupt"):
        source(path).scan()


def test_a_demo_without_images_is_named_and_can_be_skipped(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 2, 1: 3, 2: 2})
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/agentview_image"]
    with pytest.raises(SourceError, match=r"d\.hdf5: episode 1 \(demo_1\): holds no images"):
        source(path).scan()
    index = make_source("hdf5", {"path": str(path), "state_key": "obs/eef_pos"}, on_error="skip").scan()
    assert [e.index for e in index.episodes] == [0, 2]
    assert len(index.skipped) == 1 and "demo_1" in index.skipped[0]


def test_a_low_dim_file_points_to_robomimics_renderer(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 2}, images=False, segmentation=False)
    with pytest.raises(SourceError, match="low-dim observations only.*dataset_states_to_obs.py"):
        source(path).scan()


def test_another_camera_is_listed_when_the_key_is_wrong(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 2})
    with pytest.raises(
        SourceError, match=r"no 'obs/eye_in_hand_image'; image keys here: obs/agentview_image"
    ):
        source(path, camera_key="obs/eye_in_hand_image").scan()


def test_bad_vectors_name_the_key_and_frame(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 3})
    with pytest.raises(SourceError, match=r"episode 0 \(demo_0\): no state dataset 'obs/joint_pos'"):
        make_source("hdf5", {"path": str(path), "state_key": "obs/joint_pos"}).scan()
    with h5py.File(path, "a") as f:
        f["data/demo_0/actions"][2, 1] = np.nan
    with pytest.raises(SourceError, match=r"episode 0 \(demo_0\): frame 2: action \(actions\) is not finite"):
        source(path).scan()


def test_not_a_robomimic_file(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(SourceError, match=r"other\.h5: no 'data' group"):
        source(path).scan()


def test_segmentation_ids_above_u8_are_refused(tmp_path):
    path = write_robomimic(tmp_path / "d.hdf5", {0: 3})
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/agentview_segmentation_instance"][1, 0, 0, 0] = 300
    src = source(path)
    src.scan()  # names come from the first and last frames; frame 1 holds the bad id
    with pytest.raises(SourceError, match=r"episode 0 \(demo_0\) frames 0\.\.2: .*holds ids 0\.\.300"):
        src.read(0, 3)


def test_inspect_lists_demos_filters_cameras_and_segmentations(tmp_path):
    from pipeline.sources.inspect import format_report, inspect_path

    path = write_robomimic(tmp_path / "d.hdf5", {0: 2, 1: 3, 2: 4}, filters={"valid": [2], "train": [0, 1]})
    report = inspect_path(path)
    (f,) = report["files"]
    assert (f["demos"], f["frames"], f["fps"], f["task"]) == (3, 9, 15.0, "Lift")
    assert f["filters"] == {"train": 2, "valid": 1}
    assert report["cameras"] == ["obs/agentview_image"]
    assert report["segmentations"] == ["obs/agentview_segmentation_instance"]
    assert report["keys"]["obs/eef_pos"] == {"dtype": "float32", "shape": [3]}
    assert report["keys"]["states"]["shape"] == [7]
    text = format_report(report)
    assert "robomimic HDF5, 3 demos, 9 frames, 15 Hz" in text and "train (2), valid (1)" in text
