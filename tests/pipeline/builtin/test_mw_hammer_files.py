"""The rendered mw_hammer episodes written as a robomimic HDF5 file, a diffusion_policy replay buffer
and ROS 1 bags (the built-in writers of mw_hammer_hdf5 / _replay / _bag) go through `soft features`
into stores whose frames equal the LeRobot copy's, frame for frame; the HDF5 file's segmentation
observations are its ground truth and run through eval-seg; a bad file stops with one line and
leaves the earlier store as it was."""

from __future__ import annotations

import csv
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr

from pipeline.builtin import mw_hammer, mw_hammer_bag, mw_hammer_hdf5, mw_hammer_replay, writer
from pipeline.cli import main
from pipeline.sources import make_source

pytestmark = pytest.mark.integration

FRAMES = ("image", "action", "state", "episode_index", "frame_index")
STATE_KEYS = '["obs/hand_pos", "obs/gripper_open"]'


def lerobot_items(root: Path, frames: int | None = None) -> list[writer.Item]:
    """The LeRobot copy's episodes (frames, GT masks, actions, states), at most `frames` each."""
    src = make_source("lerobot", {"root": str(root)})
    index = src.scan()
    lo, hi = index.episode_bounds()
    items = []
    for a, b in zip(lo, hi):
        d = src.read(int(a), int(min(b, a + frames)) if frames else int(b))
        items.append(writer.Item(d["image"], d["gt_masks"], d["action"], d["state"], mw_hammer.ENV_NAME))
    return items


def write_format(module, folder: Path, items: list[writer.Item]) -> Path:
    folder.mkdir(parents=True)
    spec = mw_hammer.spec({"episodes": len(items), "seed": 0}, generator=module.NAME)
    module.write_all(folder, iter(items), spec, sum(len(i.images) for i in items))
    return folder


@pytest.fixture(scope="module")
def formats(tmp_path_factory, hammer_ds):
    tmp = tmp_path_factory.mktemp("formats")
    items = lerobot_items(hammer_ds)
    reg = tmp / "reg"
    reg.mkdir()
    hdf5 = write_format(mw_hammer_hdf5, tmp / "hdf5", items) / mw_hammer_hdf5.FILE
    replay = write_format(mw_hammer_replay, tmp / "replay", items) / mw_hammer_replay.STORE
    bags = write_format(mw_hammer_bag, tmp / "bag", items)
    entries = {
        "ref": f'kind = "lerobot"\nroot = "{hammer_ds}"\n',
        "h5": f'kind = "hdf5"\npath = "{hdf5}"\nstate_key = {STATE_KEYS}\n',
        "rb": f'kind = "replay_buffer"\npath = "{replay}"\nfps = 80\n',
        "bag": f'kind = "mcap"\npath = "{bags}"\nimage_topic = "{mw_hammer_bag.IMAGE_TOPIC}"\n'
        f'action_topic = "/action"\nstate_topic = "/state"\n',
    }
    for name, body in entries.items():
        (reg / f"{name}.toml").write_text(body)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(reg))
        stores = {}
        for name in entries:
            stores[name] = tmp / f"{name}.zarr"
            assert ingest(name, stores[name]) == 0
        yield {
            "tmp": tmp,
            "stores": stores,
            "hdf5": hdf5,
            "replay": replay,
            "bags": bags,
            "reg": reg,
            "mp": mp,
        }


def ingest(dataset: str, store: Path, *extra: str) -> int:
    return main(
        [
            "features",
            "--dataset",
            dataset,
            "--store",
            str(store),
            "--only",
            "ingest",
            "--no-progress",
            "--no-report",
            *extra,
        ]
    )


@pytest.mark.parametrize("name", ["h5", "rb", "bag"])
def test_each_format_ingests_the_lerobot_frames(formats, name):
    ref = zarr.open_group(str(formats["stores"]["ref"]), mode="r")
    got = zarr.open_group(str(formats["stores"][name]), mode="r")
    assert got["frames/image"].shape == ref["frames/image"].shape and ref["frames/image"].shape[0] > 100
    for key in FRAMES:
        np.testing.assert_array_equal(got[f"frames/{key}"][:], ref[f"frames/{key}"][:], err_msg=key)
    np.testing.assert_allclose(got["frames/timestamp"][:], ref["frames/timestamp"][:], atol=1e-6)
    np.testing.assert_array_equal(got["episodes/from"][:], ref["episodes/from"][:])


def test_the_hdf5_segmentation_is_the_ground_truth(formats):
    ref = zarr.open_group(str(formats["stores"]["ref"]), mode="r")
    got = zarr.open_group(str(formats["stores"]["h5"]), mode="r")
    np.testing.assert_array_equal(got["ground_truth/masks"][:], ref["ground_truth/masks"][:])
    assert len(np.unique(got["ground_truth/masks"][:])) == 5  # background + mw_hammer's four objects


def test_a_robomimic_file_runs_through_eval_seg(formats, hammer_ds, capsys):
    tmp = formats["tmp"]
    short = (
        write_format(mw_hammer_hdf5, tmp / "short", lerobot_items(hammer_ds, frames=6)) / mw_hammer_hdf5.FILE
    )
    (formats["reg"] / "h5_short.toml").write_text(
        f'kind = "hdf5"\npath = "{short}"\nstate_key = {STATE_KEYS}\n'
    )
    out = tmp / "seg_out"
    code = main(
        [
            "eval-seg",
            "--dataset",
            "h5_short",
            "--store",
            str(tmp / "short.zarr"),
            "--frames",
            "4",
            "--out",
            str(out),
            "--set",
            "ingest.size=112",
            "--set",
            "run.chunk_frames=4",
            "--set",
            "background.n_reference=2",
            "--no-progress",
        ]
    )
    assert code == 0
    assert "FG-ARI" in capsys.readouterr().out
    with (out / "seg.csv").open() as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert rows["SOFT"]["frames"] == "4" and rows["SOFT"]["dataset"] == "h5_short"
    # the GT's own patches score high only if the masks line up with the frames (not flipped, not shifted)
    assert float(rows["GT patches + CRF"]["fg_ari"]) > 0.5


def test_bad_files_stop_with_one_line_and_keep_the_earlier_store(formats, capsys, tmp_path):
    """A truncated HDF5 file, a demo without images, episode_ends that disagree with the data and a
    bag without its image topic: each stops `soft features` with one error line naming the file and
    the episode, and the store an earlier run made is unchanged."""
    hdf5, replay = formats["hdf5"], formats["replay"]

    def truncate(p: Path) -> None:
        raw = p.read_bytes()
        p.write_bytes(raw[: len(raw) // 3])

    def drop_images(p: Path) -> None:
        with h5py.File(p, "a") as f:
            del f["data/demo_1/obs/agentview_image"]

    def bad_ends(p: Path) -> None:
        zarr.open_group(str(p), mode="r+")["meta/episode_ends"][-1] += 5

    def no_image_topic(p: Path) -> None:
        """Rewrite the first bag without its image topic (the other messages byte for byte)."""
        from rosbags.rosbag1 import Reader, Writer
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS1_NOETIC)
        bag = p / "episode_000000.bag"
        kept = p / "kept.tmp"
        with Reader(bag) as r, Writer(kept) as w:
            conns = {
                c.id: w.add_connection(c.topic, c.msgtype, typestore=ts)
                for c in r.connections
                if c.topic != mw_hammer_bag.IMAGE_TOPIC
            }
            for c, t, raw in r.messages():
                if c.id in conns:
                    w.write(conns[c.id], t, raw)
        kept.replace(bag)

    cases = [
        ("h5", hdf5, truncate, r"mw_hammer.hdf5: unreadable HDF5 file, truncated or corrupt"),
        ("h5", hdf5, drop_images, r"mw_hammer.hdf5: episode 1 \(demo_1\): holds no images"),
        (
            "rb",
            replay,
            bad_ends,
            r"mw_hammer.zarr: meta/episode_ends says 2 episodes of \d+ frames in all, but data/img has",
        ),
        (
            "bag",
            formats["bags"],
            no_image_topic,
            r"episode_000000.bag: image_topic '/camera/image/compressed' does not exist; topics present: /action",
        ),
    ]
    for name, path, damage, message in cases:
        store = formats["stores"][name]
        before = {k: zarr.open_group(str(store), mode="r")[f"frames/{k}"][:] for k in ("image", "action")}
        backup = tmp_path / f"backup_{path.name}"
        copy = shutil.copytree if path.is_dir() else shutil.copy2
        copy(path, backup)
        try:
            damage(path)
            capsys.readouterr()
            assert ingest(name, store, "--force") == 2, name
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and err.startswith("error: "), err
            assert re.search(message, err), err
            after = zarr.open_group(str(store), mode="r")
            for k, v in before.items():
                np.testing.assert_array_equal(after[f"frames/{k}"][:], v)
        finally:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
            copy(backup, path)
