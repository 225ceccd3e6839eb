"""LeRobotSource on real datasets written by lerobot's LeRobotDataset.create."""

from __future__ import annotations

import io
import pickle
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fixtures_data import expected_action, expected_frame, expected_state, make_lerobot_dataset
from PIL import Image

from pipeline.sources import SourceError, make_source
from pipeline.sources.lerobot import LeRobotSource


def _closest_frame(img: np.ndarray, episode: int, n: int, size) -> int:
    """Which frame of `episode` a decoded image is (lossy video: nearest expected image)."""
    errs = [np.abs(img.astype(np.int32) - expected_frame(episode, k, size)).mean() for k in range(n)]
    return int(np.argmin(errs))


@pytest.fixture(scope="module")
def video_ds(tmp_path_factory):
    return make_lerobot_dataset(
        tmp_path_factory.mktemp("lr") / "ds", episodes=3, frames=[9, 5, 7], size=(32, 48)
    )


def test_scan_and_full_read_match_what_was_written(video_ds):
    src = LeRobotSource(video_ds)
    ix = src.scan()
    assert [e.length for e in ix.episodes] == [9, 5, 7]
    assert ix.image_shape == (32, 48, 3) and ix.action_dim == 4 and ix.state_dim == 3
    assert ix.fps == 10 and ix.episodes[0].task == "pick up the cup" and not ix.has_ground_truth
    d = src.read(0, ix.n_frames)
    assert d["image"].shape == (21, 32, 48, 3) and d["image"].dtype == np.uint8
    assert d["episode_index"].tolist() == [0] * 9 + [1] * 5 + [2] * 7
    assert d["frame_index"].tolist() == [*range(9), *range(5), *range(7)]
    lengths = {0: 9, 1: 5, 2: 7}
    for i, (ep, k) in enumerate(zip(d["episode_index"], d["frame_index"])):
        np.testing.assert_allclose(d["action"][i], expected_action(ep, k))
        np.testing.assert_allclose(d["state"][i], expected_state(ep, k))
        assert _closest_frame(d["image"][i], ep, lengths[ep], (32, 48)) == k
    np.testing.assert_allclose(d["timestamp"], d["frame_index"] / 10.0, atol=1e-6)
    assert d["action"].dtype == np.float32 and d["timestamp"].dtype == np.float64


def test_chunked_threaded_and_pickled_reads_equal_one_pass(video_ds):
    src = LeRobotSource(video_ds)
    n = src.scan().n_frames
    full = src.read(0, n)
    bounds = [(a, min(a + 4, n)) for a in range(0, n, 4)]
    with ThreadPoolExecutor(3) as pool:
        parts = list(pool.map(lambda ab: src.read(*ab), bounds))
    np.testing.assert_array_equal(np.concatenate([p["image"] for p in parts]), full["image"])
    clone = pickle.loads(pickle.dumps(src))
    backwards = [clone.read(a, b) for a, b in reversed(bounds)][::-1]
    np.testing.assert_array_equal(np.concatenate([p["image"] for p in backwards]), full["image"])
    np.testing.assert_array_equal(clone.read(7, 12)["action"], full["action"][7:12])


def test_episode_subset_and_factory(video_ds):
    src = make_source("lerobot", {"root": str(video_ds), "episodes": [2, 0], "description": "x"}, "raise")
    ix = src.scan()
    assert [e.index for e in ix.episodes] == [2, 0]
    d = src.read(0, ix.n_frames)
    assert d["episode_index"].tolist() == [2] * 7 + [0] * 9
    assert src.describe()["episodes"] == [2, 0]
    with pytest.raises(SourceError, match=r"episodes \[5\] do not exist"):
        LeRobotSource(video_ds, episodes=[5]).scan()
    with pytest.raises(SourceError, match="valid options"):
        make_source("lerobot", {"root": str(video_ds), "camera": "x"}, "raise")


def test_unknown_keys_list_what_exists(video_ds):
    with pytest.raises(SourceError, match=r"observation\.images\.front"):
        LeRobotSource(video_ds, camera_key="observation.images.wrist").scan()
    with pytest.raises(SourceError, match=r"'actions'.*features"):
        LeRobotSource(video_ds, action_key="actions").scan()


def test_image_features_are_read_exactly_and_second_camera_chosen(tmp_path):
    root = make_lerobot_dataset(
        tmp_path / "img",
        episodes=2,
        frames=4,
        size=(16, 24),
        use_videos=False,
        extra_camera_key="observation.images.top",
    )
    d = LeRobotSource(root).read(0, 8)
    np.testing.assert_array_equal(d["image"][5], expected_frame(1, 1, (16, 24)))
    top = LeRobotSource(root, camera_key="observation.images.top").read(0, 8)
    np.testing.assert_array_equal(top["image"][5], 255 - expected_frame(1, 1, (16, 24)))


def test_ground_truth_sidecar(tmp_path):
    import zarr

    root = make_lerobot_dataset(tmp_path / "gt", episodes=2, frames=5, size=(16, 16))
    masks = (np.arange(10)[:, None, None] + np.zeros((1, 16, 16))).astype(np.uint8)
    g = zarr.open_group(str(root / "soft_ground_truth.zarr"), mode="w", zarr_format=3)
    g.create_array("masks", data=masks, chunks=(4, 16, 16))
    g.attrs["names"] = {"1": "hammer", "2": "nail"}
    src = LeRobotSource(root, episodes=[1])
    ix = src.scan()
    assert ix.has_ground_truth and ix.ground_truth_names == {1: "hammer", 2: "nail"}
    d = src.read(1, 4)
    assert d["gt_masks"].shape == (3, 16, 16) and d["gt_masks"].dtype == np.uint8
    assert d["gt_masks"][:, 0, 0].tolist() == [6, 7, 8]  # global index of episode 1 frame k is 5 + k


# ---- bad input -------------------------------------------------------------------------------


def test_root_without_info_json(tmp_path):
    (tmp_path / "meta").mkdir()
    with pytest.raises(SourceError, match=r"meta/info\.json: not found"):
        LeRobotSource(tmp_path).scan()
    with pytest.raises(SourceError, match="does not exist"):
        LeRobotSource(tmp_path / "nowhere").scan()


def test_hub_repo_offline_says_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(SourceError, match=r"not reachable.*hf download someone/data"):
        LeRobotSource(tmp_path / "copy", repo_id="someone/data").scan()


def _rewrite_data(root, fn):
    path = root / "data/chunk-000/file-000.parquet"
    pq.write_table(fn(pq.read_table(path)), path)


def test_episode_with_zero_frames(tmp_path):
    root = make_lerobot_dataset(tmp_path / "z", episodes=3, frames=4, size=(16, 16))
    _rewrite_data(root, lambda t: t.filter(pa.compute.not_equal(t["episode_index"], 1)))
    with pytest.raises(SourceError, match=r"file-000\.parquet: episode 1 has zero frames"):
        LeRobotSource(root).scan()
    src = LeRobotSource(root, on_error="skip")
    ix = src.scan()
    assert [e.index for e in ix.episodes] == [0, 2] and "episode 1" in ix.skipped[0]
    d = src.read(0, ix.n_frames)
    assert d["episode_index"].tolist() == [0] * 4 + [2] * 4
    np.testing.assert_allclose(d["action"][4], expected_action(2, 0))


def test_nan_and_infinite_actions(tmp_path):
    bad = np.array([0, np.nan, 0, 0], np.float32)
    root = make_lerobot_dataset(
        tmp_path / "nan", episodes=3, frames=5, size=(16, 16), actions_override={(1, 3): bad}
    )
    with pytest.raises(SourceError, match=r"episode 1 frame 3: action 'action' is not finite"):
        LeRobotSource(root).scan()
    ix = LeRobotSource(root, on_error="skip").scan()
    assert [e.index for e in ix.episodes] == [0, 2]
    inf = np.array([np.inf, 0, 0, 0], np.float32)
    root2 = make_lerobot_dataset(
        tmp_path / "inf", episodes=1, frames=3, size=(16, 16), actions_override={(0, 2): inf}
    )
    with pytest.raises(SourceError, match=r"episode 0 frame 2"):
        LeRobotSource(root2).scan()


def test_mixed_resolution(tmp_path):
    root = make_lerobot_dataset(tmp_path / "mix", episodes=2, frames=3, size=(16, 16), use_videos=False)
    cam = "observation.images.front"

    def shrink(t):
        cells = t[cam].to_pylist()
        for i, ep in enumerate(t["episode_index"].to_pylist()):
            if ep == 1:
                buf = io.BytesIO()
                Image.fromarray(expected_frame(1, i, (20, 12))).save(buf, format="PNG")
                cells[i] = {"bytes": buf.getvalue(), "path": None}
        return t.set_column(
            t.schema.get_field_index(cam), cam, pa.array(cells, type=t.schema.field(cam).type)
        )

    _rewrite_data(root, shrink)
    with pytest.raises(SourceError, match=r"episode 1 frame 0: image is 20x12 but episode 0 is 16x16"):
        LeRobotSource(root).scan()
    ix = LeRobotSource(root, on_error="skip").scan()
    assert [e.index for e in ix.episodes] == [0] and ix.image_shape == (16, 16, 3)


def test_undecodable_video(tmp_path):
    root = make_lerobot_dataset(tmp_path / "bad", episodes=2, frames=4, size=(16, 16))
    video = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    video.write_bytes(
        np.random.default_rng(0).integers(0, 255, video.stat().st_size, dtype=np.uint8).tobytes()
    )
    with pytest.raises(SourceError, match=r"file-000\.mp4: episode 0 frame 0: video cannot be decoded"):
        LeRobotSource(root).scan()
    with pytest.raises(SourceError, match="every episode was skipped"):
        LeRobotSource(root, on_error="skip").scan()


def test_v21_layout_per_episode_files(tmp_path):
    from fixtures_data import make_lerobot_v21_dataset

    root = make_lerobot_v21_dataset(tmp_path / "v21", episodes=3, frames=[6, 4, 5], size=(32, 32))
    assert (root / "videos/chunk-000/observation.images.front/episode_000002.mp4").is_file()
    src = LeRobotSource(root)
    ix = src.scan()
    assert [e.length for e in ix.episodes] == [6, 4, 5] and ix.episodes[1].task == "pick up the cup"
    d = src.read(0, 15)
    assert d["episode_index"].tolist() == [0] * 6 + [1] * 4 + [2] * 5
    for i, (ep, k) in enumerate(zip(d["episode_index"], d["frame_index"])):
        assert _closest_frame(d["image"][i], ep, {0: 6, 1: 4, 2: 5}[ep], (32, 32)) == k
        np.testing.assert_allclose(d["action"][i], expected_action(ep, k))
    np.testing.assert_array_equal(LeRobotSource(root, episodes=[2]).read(1, 3)["image"], d["image"][11:13])
    (root / "meta/episodes.jsonl").unlink()
    with pytest.raises(SourceError, match=r"episodes\.jsonl: not found"):
        LeRobotSource(root).scan()


def test_an_episode_subset_hashes_only_the_files_it_reads(tmp_path, monkeypatch):
    """With `episodes=`, data/ and videos/ files no chosen episode reads stay out of the content
    digest: a few episodes of a large dataset do not hash the whole dataset."""
    monkeypatch.setenv("SOFT_CACHE_DIR", str(tmp_path / "cache"))
    root = make_lerobot_dataset(tmp_path / "ds", episodes=2, frames=4, size=(16, 16))
    used = root / LeRobotSource(root, episodes=[0])._load_meta(root)[2][0].data_file
    unused = used.with_name("file-999.parquet")  # a file of episodes outside the subset
    subset, whole = LeRobotSource(root, episodes=[0]), LeRobotSource(root)
    before = subset.describe()["content"], whole.describe()["content"]
    unused.write_bytes(b"not read by episode 0")
    assert subset.describe()["content"] == before[0]
    assert whole.describe()["content"] != before[1]
    used.write_bytes(used.read_bytes() + b"\0")  # a file episode 0 reads
    assert subset.describe()["content"] != before[0]
