import numpy as np
import pytest
import zarr

from pipeline.builtin import writer

H = W = 64


def _spec(**options):
    return writer.Spec(
        generator="toy",
        repo_id="soft/toy",
        fps=10,
        height=H,
        width=W,
        action_names=("a",),
        state_names=("s0", "s1"),
        gt_names={1: "square"},
        options={"episodes": 3, **options},
    )


def _item(i: int) -> writer.Item:
    t = 4 + i
    rng = np.random.default_rng(i)
    images = rng.integers(0, 255, (t, H, W, 3), dtype=np.uint8)
    masks = np.zeros((t, H, W), np.uint8)
    masks[:, 10 : 20 + i, 10:20] = 1
    return writer.Item(
        images=images,
        masks=masks,
        actions=np.full((t, 1), i, np.float32),
        states=np.zeros((t, 2), np.float32),
        task="toy task",
    )


def test_interrupted_generation_resumes_without_redoing_items(tmp_path):
    calls: list[int] = []

    def flaky(i):
        calls.append(i)
        if i == 2 and calls.count(2) == 1:
            raise KeyboardInterrupt
        return _item(i)

    root = tmp_path / "toy"
    with pytest.raises(KeyboardInterrupt):
        writer.build(root, _spec(), flaky, 3, progress=False)
    assert not root.exists()  # nothing half-written at the final path
    assert sorted(p.name for p in (tmp_path / "toy.partial" / "items").glob("*.npz")) == [
        "item_000000.npz",
        "item_000001.npz",
    ]
    writer.build(root, _spec(), flaky, 3, progress=False)
    assert calls == [0, 1, 2, 2]
    assert not (tmp_path / "toy.partial").exists()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("soft/toy", root=root, video_backend="pyav")
    assert ds.num_episodes == 3 and len(ds) == 4 + 5 + 6
    gt = zarr.open_group(str(root / writer.GT_STORE), mode="r")
    assert gt["masks"].shape == (15, H, W)
    assert gt.attrs["names"] == {"1": "square"}
    # frame 9 is episode 2's first frame: its square is 12 rows tall
    assert int(gt["masks"][9].sum()) == 12 * 10
    assert float(ds[9]["action"].reshape(-1)[0]) == 2.0  # lerobot returns shape-(1,) features as scalars


def test_failed_attempts_are_skipped_and_counted(tmp_path):
    def every_other(i):
        return _item(i) if i % 2 == 0 else writer.Item.failed()

    root = writer.build(tmp_path / "toy", _spec(), every_other, 2, max_attempts=5, progress=False)
    info = writer.read_marker(root)
    assert info["episodes"] == 2 and info["attempts"] == 3
    assert info["success_rate"] == pytest.approx(2 / 3)
    with pytest.raises(writer.BuiltinError, match="only 1 of 2 attempts"):
        writer.build(tmp_path / "other", _spec(), every_other, 2, max_attempts=2, progress=False)


def test_refuses_foreign_or_differently_generated_roots(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(writer.DatasetExistsError, match="not a built-in dataset"):
        writer.build(foreign, _spec(), _item, 1, progress=False)
    root = writer.build(tmp_path / "toy", _spec(episodes=1), _item, 1, progress=False)
    with pytest.raises(writer.DatasetExistsError, match="options"):
        writer.build(root, _spec(episodes=2), _item, 2, progress=False)
    writer.build(root, _spec(episodes=2), _item, 2, progress=False, force=True)
    assert writer.read_marker(root)["episodes"] == 2


def test_dataset_with_another_ground_truth_convention_is_refused_then_regenerated(tmp_path):
    """A dataset whose GT ids differ from this version's (e.g. the table once had an id) is not reused."""
    import dataclasses

    root = tmp_path / "ds"
    writer.build(root, _spec(), _item, 3, progress=False)
    old = dataclasses.replace(_spec(), gt_names={1: "square", 2: "table"})
    with pytest.raises(writer.DatasetExistsError, match="older version"):
        writer.build(root, old, _item, 3, progress=False)
    assert writer.read_marker(root)["gt_names"] == {"1": "square"}  # untouched
    writer.build(root, old, _item, 3, progress=False, force=True)
    assert writer.read_marker(root)["gt_names"] == {"1": "square", "2": "table"}


def test_dataset_with_video_frames_is_refused_then_regenerated(tmp_path):
    """A dataset written before frames were lossless (no frame_format in the marker) is not reused."""
    import json

    root = tmp_path / "ds"
    writer.build(root, _spec(), _item, 3, progress=False)
    marker = writer.read_marker(root)
    assert marker["frame_format"] == "png"
    del marker["frame_format"]
    (root / writer.MARKER).write_text(json.dumps(marker))
    with pytest.raises(writer.DatasetExistsError, match="lossy video"):
        writer.build(root, _spec(), _item, 3, progress=False)
    assert "frame_format" not in writer.read_marker(root)  # untouched
    writer.build(root, _spec(), _item, 3, progress=False, force=True)
    assert writer.read_marker(root)["frame_format"] == "png"
    assert not (root / "images").exists()
