"""diffusion_policy replay buffers written with zarr (v2 as diffusion_policy writes them, and v3,
and a .zarr.zip): frames, vectors, episodes, and the errors a bad store gets."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr
from fixtures_data import expected_action, expected_frame, expected_state

from pipeline.sources import make_source
from pipeline.sources.base import SourceError

SIZE = (16, 20)
LENGTHS = (3, 5, 2)


def write_replay_buffer(
    path: Path, lengths=LENGTHS, zarr_format: int = 2, ends: list[int] | None = None
) -> Path:
    """data/img frame k of episode i = expected_frame(i, k); data/action, data/state likewise;
    data/keypoint (N, 2, 2), an extra state part; meta/episode_ends the running sums (or `ends`)."""
    root = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    pairs = [(i, k) for i, n in enumerate(lengths) for k in range(n)]
    h, w = SIZE
    root.create_array(
        "data/img", data=np.stack([expected_frame(i, k, SIZE) for i, k in pairs]), chunks=(1, h, w, 3)
    )
    root.create_array("data/action", data=np.stack([expected_action(i, k, 2) for i, k in pairs]))
    root.create_array("data/state", data=np.stack([expected_state(i, k, 5) for i, k in pairs]))
    root.create_array("data/keypoint", data=np.arange(len(pairs) * 4, dtype=np.float32).reshape(-1, 2, 2))
    root.create_array("meta/episode_ends", data=np.asarray(ends or np.cumsum(lengths), np.int64))
    return path


def source(path: Path, **opts):
    return make_source("replay_buffer", {"path": str(path), **opts})


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_frames_and_vectors_per_episode(tmp_path, zarr_format):
    path = write_replay_buffer(tmp_path / "rb.zarr", zarr_format=zarr_format)
    src = source(path, fps=5)
    index = src.scan()
    assert [(e.index, e.length) for e in index.episodes] == [(0, 3), (1, 5), (2, 2)]
    assert (index.fps, index.image_shape, index.action_dim, index.state_dim) == (5.0, (*SIZE, 3), 2, 5)
    out = src.read(2, 9)
    pairs = [(0, 2), *[(1, k) for k in range(5)], (2, 0)]
    np.testing.assert_array_equal(out["image"], [expected_frame(i, k, SIZE) for i, k in pairs])
    np.testing.assert_array_equal(out["action"], [expected_action(i, k, 2) for i, k in pairs])
    np.testing.assert_array_equal(out["state"], [expected_state(i, k, 5) for i, k in pairs])
    np.testing.assert_array_equal(out["episode_index"], [i for i, _ in pairs])
    np.testing.assert_allclose(out["timestamp"], [k / 5 for _, k in pairs])


def test_state_from_several_keys_and_the_data_prefix(tmp_path):
    path = write_replay_buffer(tmp_path / "rb.zarr")
    src = source(path, state_key=["data/state", "keypoint"], camera_key="data/img")
    index = src.scan()
    assert index.state_dim == 9
    out = src.read(0, 2)
    np.testing.assert_array_equal(out["state"][1], np.append(expected_state(0, 1, 5), [4, 5, 6, 7]))


def test_a_zip_store_reads_the_same(tmp_path):
    path = write_replay_buffer(tmp_path / "rb.zarr")
    zipped = tmp_path / "rb.zarr.zip"
    with zipfile.ZipFile(zipped, "w") as z:
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            z.write(f, f.relative_to(path).as_posix())
    a, b = source(path), source(zipped)
    np.testing.assert_array_equal(a.read(0, 10)["image"], b.read(0, 10)["image"])
    copy = pickle.loads(pickle.dumps(b))
    np.testing.assert_array_equal(copy.read(4, 6)["state"], a.read(4, 6)["state"])


def test_episodes_choose(tmp_path):
    path = write_replay_buffer(tmp_path / "rb.zarr")
    assert [e.index for e in source(path, episodes=2).scan().episodes] == [0, 1]
    src = source(path, episodes=[2, 0])
    assert [e.index for e in src.scan().episodes] == [2, 0]
    np.testing.assert_array_equal(src.read(0, 2)["image"], [expected_frame(2, k, SIZE) for k in range(2)])


def test_episode_ends_that_disagree_with_the_data_are_named(tmp_path):
    path = write_replay_buffer(tmp_path / "rb.zarr", ends=[3, 8, 12])
    with pytest.raises(
        SourceError,
        match=r"rb\.zarr: meta/episode_ends says 3 episodes of 12 frames in all, but data/img has 10",
    ):
        source(path).scan()
    path = write_replay_buffer(tmp_path / "rb2.zarr", ends=[3, 3, 10])
    with pytest.raises(SourceError, match=r"not increasing: episode 1 ends at 3, after 3"):
        source(path).scan()


def test_missing_arrays_are_listed(tmp_path):
    path = write_replay_buffer(tmp_path / "rb.zarr")
    with pytest.raises(
        SourceError, match=r"no 'data/camera'; arrays under data/: action, img, keypoint, state"
    ):
        source(path, camera_key="camera").scan()
    with pytest.raises(SourceError, match=r"no state dataset 'data/agent_pos'"):
        source(path, state_key="agent_pos").scan()
    (tmp_path / "empty").mkdir()
    zarr.open_group(str(tmp_path / "empty" / "x.zarr"), mode="w").create_array(
        "data/img", data=np.zeros((1, 2, 2, 3), np.uint8)
    )
    with pytest.raises(SourceError, match="no meta/episode_ends"):
        source(tmp_path / "empty" / "x.zarr").scan()


def test_a_non_finite_action_is_named_and_can_be_skipped(tmp_path):
    path = write_replay_buffer(tmp_path / "rb.zarr")
    zarr.open_group(str(path), mode="r+")["data/action"][4, 0] = np.inf  # episode 1 frame 1
    with pytest.raises(
        SourceError, match=r"episode 1 frame 1 \(data row 4\): action or state is not finite \(action \[inf"
    ):
        source(path).scan()
    index = make_source("replay_buffer", {"path": str(path)}, on_error="skip").scan()
    assert [e.index for e in index.episodes] == [0, 2] and "episode 1" in index.skipped[0]


def test_inspect_lists_episodes_and_arrays(tmp_path):
    from pipeline.sources.inspect import format_report, inspect_path

    report = inspect_path(write_replay_buffer(tmp_path / "rb.zarr"))
    assert (report["episodes"], report["frames"], report["zarr_format"]) == (3, 10, 2)
    assert report["episode_frames"] == {"min": 2, "median": 3.0, "max": 5}
    assert report["cameras"] == ["data/img"]
    assert report["arrays"]["data/keypoint"] == {"dtype": "float32", "shape": [2, 2]}
    assert "3 episodes, 10 frames (per episode 2 / 3 / 5" in format_report(report)
