"""Helpers of the command-line tests: run `soft ...` in-process, read its run table and its stores,
write the LeRobot copy of given episodes.

Test modules import the helpers as `cli_support` (this module, registered under that name): every
directory's conftest is called `conftest`, so `from conftest import ...` would depend on which one pytest
imported last.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.cli import main

sys.modules["cli_support"] = sys.modules[__name__]

# What every source must give frame for frame, whatever its container.
FRAME_ARRAYS = ("frames/image", "frames/action", "frames/state", "frames/episode_index", "frames/frame_index")


@dataclass
class Result:
    """One `soft ...` call: exit code, stdout, stderr."""

    code: int
    out: str
    err: str

    def table(self) -> dict[str, tuple[str, int]]:
        """stage -> (status, chunks run) from the run table `soft features` prints."""
        rows = {}
        for line in self.out.splitlines():
            cells = line.split()
            if len(cells) == 5 and cells[2].isdigit() and cells[0] != "stage":
                rows[cells[0]] = (cells[1], int(cells[2]))
        return rows


@pytest.fixture
def soft(capsys):
    """`soft(*argv)`: run the command line's main() with these arguments; returns a Result."""

    def run(*argv) -> Result:
        capsys.readouterr()  # what came before belongs to the caller
        code = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        return Result(code, out, err)

    return run


def features_argv(dataset: str, store: Path, *extra, sets=()) -> list[str]:
    """`soft features` for `dataset` into `store`, without progress bars."""
    argv = ["features", "--dataset", dataset, "--store", str(store), "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    return [*argv, *map(str, extra)]


def read_store(store: Path, names=None) -> dict[str, np.ndarray]:
    """Every published array of `store` (or just `names`), by "group/array"."""
    g = zarr.open_group(str(store), mode="r")
    if names is not None:
        return {n: g[n][...] for n in names}
    return {f"{gn}/{an}": a[...] for gn, grp in g.groups() for an, a in grp.arrays()}


def store_attrs(store: Path) -> dict:
    return dict(zarr.open_group(str(store), mode="r").attrs)


def assert_same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray], names=None) -> None:
    """Arrays `names` (default: all, and the same names) equal, element for element."""
    if names is None:
        assert sorted(a) == sorted(b)
        names = sorted(a)
    for n in names:
        assert a[n].shape == b[n].shape, (n, a[n].shape, b[n].shape)
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)


def mark_group(store: Path, group: str) -> Path:
    """Drop a sentinel file into the folder of one of a published group's arrays (not the group's own
    folder, whose listing zarr reads). A run that leaves the group as it was keeps it; a run that
    recomputes the stage publishes a new group folder without it."""
    array = next(p for p in sorted((Path(store) / group).iterdir()) if (p / "zarr.json").exists())
    sentinel = array / "SENTINEL_test"
    sentinel.write_text("left by the test")
    return sentinel


def copy_store(store: Path, to: Path) -> Path:
    shutil.copytree(store, to)
    return to


@dataclass
class Episode:
    """The frames of one episode as the store must end up with them."""

    images: np.ndarray  # (T, H, W, 3) uint8
    actions: np.ndarray  # (T, A) float32
    states: np.ndarray  # (T, S) float32
    masks: np.ndarray | None = None  # (T, H, W) uint8 ground-truth ids


def write_lerobot_copy(
    root: Path, episodes: list[Episode], *, fps: float, gt_names: dict[int, str] | None = None
) -> Path:
    """The same episodes as a LeRobot v3.0 dataset written by lerobot's own writer, frames as PNG
    images (lossless); ground-truth masks, when given, as the `soft_ground_truth.zarr` sidecar
    (docs/sources.md) indexed by the dataset's global frame index."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    h, w = episodes[0].images.shape[1:3]
    features = {
        "observation.images.front": {
            "dtype": "image",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        },
        "action": {"dtype": "float32", "shape": (episodes[0].actions.shape[1],), "names": None},
        "observation.state": {"dtype": "float32", "shape": (episodes[0].states.shape[1],), "names": None},
    }
    ds = LeRobotDataset.create(
        repo_id="test/cli_copy", fps=int(fps), features=features, root=root, use_videos=False
    )
    for ep in episodes:
        for k in range(len(ep.images)):
            ds.add_frame(
                {
                    "observation.images.front": ep.images[k],
                    "action": ep.actions[k].astype(np.float32),
                    "observation.state": ep.states[k].astype(np.float32),
                    "task": "the same episodes",
                }
            )
        ds.save_episode()
    ds.finalize()
    if gt_names is not None:
        masks = np.concatenate([ep.masks for ep in episodes]).astype(np.uint8)
        g = zarr.open_group(str(root / "soft_ground_truth.zarr"), mode="w")
        g.create_array("masks", data=masks, chunks=(8, h, w))
        g.attrs["names"] = {str(k): v for k, v in gt_names.items()}
    return root


def lerobot_entry(root: Path) -> str:
    return (
        f'kind = "lerobot"\nroot = "{root}"\ncamera_key = "observation.images.front"\n'
        'action_key = "action"\nstate_key = "observation.state"\n'
    )
