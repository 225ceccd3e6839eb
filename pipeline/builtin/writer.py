"""Resumable writing of a built-in dataset: episode cache -> LeRobot v3.0 dataset + GT sidecar zarr.

Why a cache: simulation+rendering is the slow part and LeRobot datasets cannot be
safely appended to after a crash mid-episode. Each generated item (one episode,
or one batch of static images) is saved atomically as an ``.npz`` under
``<root>.partial/items/``; an interrupted run reloads the finished items and
simulates only the missing ones. When all items exist the LeRobot dataset is
written in one pass into ``<root>.partial/dataset`` (a crash there just redoes
this pass) and renamed to ``<root>``. ``<root>/soft_builtin.json`` marks a
complete dataset and records the generator options; a later call with the same
options returns at once.

Layout of a finished root::

    <root>/meta, data                LeRobot v3.0 (written by lerobot's writer); frames are LeRobot
                                     ``image`` features (PNG inside the parquet files): lossless, so a
                                     policy trains on exactly the pixels the simulator renders at
                                     rollout (AV1 video moved frames by 2.7 grey levels on average,
                                     more than consecutive frames differ; see docs/eval.md)
    <root>/soft_ground_truth.zarr    masks (F,H,W) u8 indexed by the dataset's global `index`;
                                     attrs names = {"1": "hammer", ...} (0 = background)
    <root>/contact_sheet.png         sample frames with their GT masks overlaid
    <root>/soft_builtin.json         generator, options, success rate, timings
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.builtin.errors import BuiltinError

MARKER = "soft_builtin.json"
GT_STORE = "soft_ground_truth.zarr"
CONTACT_SHEET = "contact_sheet.png"
CAMERA_KEY = "observation.image"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
# How frames are stored; recorded in the marker so a dataset written before frames were lossless
# ("video", no key) is not silently reused.
FRAME_FORMAT = "png"


class DatasetExistsError(BuiltinError):
    """The target root holds something this generator must not overwrite."""


@dataclass
class Item:
    """One generated unit (an episode; for static scenes a batch of images kept as one episode)."""

    images: np.ndarray  # (T,H,W,3) uint8
    masks: np.ndarray  # (T,H,W) uint8 GT ids
    actions: np.ndarray  # (T,A) float32
    states: np.ndarray  # (T,S) float32
    task: str
    success: bool = True  # False: cached as an attempt, not written
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # per-frame arrays for the GT store

    @classmethod
    def failed(cls) -> Item:
        z = np.zeros((0,), dtype=np.float32)
        return cls(z, z, z, z, "", success=False)


@dataclass(frozen=True)
class Spec:
    """What the writer needs to know about a dataset besides its items."""

    generator: str
    repo_id: str
    fps: int
    height: int
    width: int
    action_names: tuple[str, ...]
    state_names: tuple[str, ...]
    gt_names: dict[int, str]
    options: dict[str, Any]  # everything that changes the content; compared on resume
    robot_type: str | None = None
    gt_attrs: dict[str, Any] = field(default_factory=dict)  # extra, documented group attrs


def _save_item(path: Path, item: Item) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    arrays = {f"extra__{k}": v for k, v in item.extra.items()}
    np.savez_compressed(
        tmp,
        images=item.images,
        masks=item.masks,
        actions=item.actions,
        states=item.states,
        task=np.array(item.task),
        success=np.array(item.success),
        **arrays,
    )
    os.replace(tmp, path)


def load_item(path: Path) -> Item:
    with np.load(path) as z:
        extra = {k[len("extra__") :]: z[k] for k in z.files if k.startswith("extra__")}
        return Item(
            images=z["images"],
            masks=z["masks"],
            actions=z["actions"],
            states=z["states"],
            task=str(z["task"]),
            success=bool(z["success"]),
            extra=extra,
        )


def lerobot_features(spec: Spec) -> dict:
    return {
        CAMERA_KEY: {
            "dtype": "image",
            "shape": (spec.height, spec.width, 3),
            "names": ["height", "width", "channels"],
        },
        STATE_KEY: {"dtype": "float32", "shape": (len(spec.state_names),), "names": list(spec.state_names)},
        ACTION_KEY: {
            "dtype": "float32",
            "shape": (len(spec.action_names),),
            "names": list(spec.action_names),
        },
    }


def read_marker(root: Path) -> dict | None:
    p = Path(root) / MARKER
    return json.loads(p.read_text()) if p.is_file() else None


def _check_root(root: Path, spec: Spec, force: bool) -> bool:
    """True when root already holds this exact dataset; removes an outdated one of ours when forced."""
    if not root.exists():
        return False
    marker = read_marker(root)
    if marker is None:
        if any(root.iterdir()):
            raise DatasetExistsError(
                f"{root} exists and is not a built-in dataset (no {MARKER}); choose another --out or remove it"
            )
        root.rmdir()
        return False
    same = marker.get("generator") == spec.generator and marker.get("options") == spec.options
    gt_names = {str(k): v for k, v in spec.gt_names.items()}
    same_gt = marker.get("gt_names", gt_names) == gt_names  # markers from before gt_names was recorded: same
    if same and not same_gt and not force:
        raise DatasetExistsError(
            f"{root} was generated by an older version whose ground truth has ids {marker.get('gt_names')}; "
            f"this version labels {gt_names} (scene furniture is background 0). Regenerate it: "
            f"`soft data --dataset <name> --force`, or remove {root}"
        )
    if same and same_gt and marker.get("frame_format", "video") != FRAME_FORMAT and not force:
        raise DatasetExistsError(
            f"{root} was generated by an older version that stored frames as lossy video; this version "
            f"stores them losslessly ({FRAME_FORMAT}) so training frames equal rollout renders. Regenerate "
            f"it: `soft data --dataset <name> --force`, or remove {root}"
        )
    if same and same_gt and marker.get("frame_format") == FRAME_FORMAT:
        return True
    if not force:
        raise DatasetExistsError(
            f"{root} holds {marker.get('generator')} with options {marker.get('options')}, "
            f"not the requested {spec.generator} {spec.options}; remove it, add --force (soft data) to replace it, or write elsewhere with --out"
        )
    shutil.rmtree(root)
    return False


def prepare(root: Path, spec: Spec, force: bool) -> tuple[Path, Path | None]:
    """Resolve root; (root, None) when it already holds this dataset, else (root, partial dir)."""
    root = Path(root).resolve()
    if _check_root(root, spec, force):
        return root, None
    partial = root.with_name(root.name + ".partial")
    spec_file = partial / "spec.json"
    # "items": the cached item format; 2 added the per-frame extras (object_state), so items cached by an
    # older interrupted run are not mixed with new ones
    spec_json = {"generator": spec.generator, "options": spec.options, "items": 2}
    if partial.exists() and (not spec_file.is_file() or json.loads(spec_file.read_text()) != spec_json):
        shutil.rmtree(partial)  # left by a run with other options: its items are not ours
    (partial / "items").mkdir(parents=True, exist_ok=True)
    spec_file.write_text(json.dumps(spec_json))
    return root, partial


def simulate(
    partial: Path,
    spec: Spec,
    make_item: Callable[[int], Item],
    want: int,
    max_attempts: int,
    progress: bool,
) -> tuple[list[Path], int]:
    """Items 0,1,2,... until `want` succeeded (cached ones are reloaded, not re-simulated).
    Returns the successful item files in order and the number of attempts."""
    from tqdm.auto import tqdm

    done: list[Path] = []
    attempts = 0
    with tqdm(total=want, desc=f"{spec.generator}: simulate", unit="ep", disable=not progress) as bar:
        for i in range(max_attempts):
            if len(done) >= want:
                break
            path = partial / "items" / f"item_{i:06d}.npz"
            if path.is_file():
                with np.load(path) as z:
                    ok = bool(z["success"])
            else:
                item = make_item(i)
                _save_item(path, item)
                ok = item.success
            attempts += 1
            if ok:
                done.append(path)
                bar.update(1)
            bar.set_postfix(succeeded=f"{len(done)}/{attempts}")
    if len(done) < want:
        raise BuiltinError(
            f"{spec.generator}: only {len(done)} of {attempts} attempts succeeded, {want} wanted; "
            f"the attempts stay cached in {partial}"
        )
    return done, attempts


def finish(root: Path, partial: Path, stage: Path, marker: dict) -> Path:
    """Mark the staged dataset complete and move it into place."""
    (stage / MARKER).write_text(json.dumps(marker, indent=2))
    root.parent.mkdir(parents=True, exist_ok=True)
    os.replace(stage, root)
    shutil.rmtree(partial)
    return root


def build(
    root: Path,
    spec: Spec,
    make_item: Callable[[int], Item],
    want: int,
    *,
    max_attempts: int | None = None,
    progress: bool = True,
    force: bool = False,
) -> Path:
    """Generate items with `make_item(i)` until `want` successful ones exist (at most
    `max_attempts` tries), then write the LeRobot dataset + GT store + contact sheet. Returns root."""
    root, partial = prepare(root, spec, force)
    if partial is None:
        return root
    t0 = time.perf_counter()
    paths, attempts = simulate(partial, spec, make_item, want, max_attempts or want, progress)
    t_sim = time.perf_counter() - t0
    t1 = time.perf_counter()
    stage = partial / "dataset"
    if stage.exists():
        shutil.rmtree(stage)
    n_frames = write_lerobot(stage, spec, paths, progress)
    marker = completion_marker(spec, len(paths), n_frames, attempts, t_sim, time.perf_counter() - t1)
    marker["repo_id"] = spec.repo_id
    return finish(root, partial, stage, marker)


def completion_marker(
    spec: Spec, episodes: int, frames: int, attempts: int, seconds_simulate: float, seconds_write: float
) -> dict:
    """What a finished generation records in its marker (every generator's common part)."""
    return {
        "generator": spec.generator,
        "options": spec.options,
        "episodes": episodes,
        "frames": frames,
        "attempts": attempts,
        "success_rate": episodes / attempts,
        "seconds_simulate": round(seconds_simulate, 2),
        "seconds_write": round(seconds_write, 2),
        "gt_names": {str(k): v for k, v in spec.gt_names.items()},
        "frame_format": FRAME_FORMAT,
    }


def item_lengths(paths: list[Path]) -> list[int]:
    out = []
    for p in paths:
        with np.load(p) as z:
            out.append(len(z["actions"]))
    return out


def read_gt_names(root: Path) -> dict[int, str]:
    """GT id -> object name from a generated dataset's sidecar; {} when it has none."""
    import zarr

    path = Path(root).expanduser() / GT_STORE
    if not path.exists():
        return {}
    names = dict(zarr.open_group(str(path), mode="r").attrs).get("names", {})
    return {int(k): str(v) for k, v in names.items()}


def read_object_states(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """(object_state, episode_index) per frame from the sidecar; KeyError/FileNotFoundError when absent."""
    import zarr

    g = zarr.open_group(str(Path(root).expanduser() / GT_STORE), mode="r")
    return np.asarray(g["object_state"][...]), np.asarray(g["episode_index"][...])


class GroundTruthWriter:
    """Writes the sidecar GT store episode by episode (single writer, so partial chunks are safe)."""

    def __init__(self, path: Path, spec: Spec, n_frames: int, first: Item):
        import zarr
        from zarr.codecs import BloscCodec

        self.g = zarr.open_group(str(path), mode="w", zarr_format=3)
        comp = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
        self.arrays = {
            "masks": self.g.create_array(
                "masks",
                shape=(n_frames, spec.height, spec.width),
                dtype="uint8",
                chunks=(min(64, n_frames), spec.height, spec.width),
                compressors=comp,
                dimension_names=("frame", "height", "width"),
            ),
            "episode_index": self.g.create_array(
                "episode_index",
                shape=(n_frames,),
                dtype="int64",
                chunks=(min(4096, n_frames),),
                dimension_names=("frame",),
            ),
        }
        for k, v in first.extra.items():
            self.arrays[k] = self.g.create_array(
                k,
                shape=(n_frames, *v.shape[1:]),
                dtype=v.dtype,
                chunks=(min(4096, n_frames), *v.shape[1:]),
                dimension_names=("frame", *[f"{k}_dim{i}" for i in range(1, v.ndim)]),
            )
        self.g.attrs.update(
            {
                "names": {str(k): v for k, v in sorted(spec.gt_names.items())},
                "background_id": 0,
                "index": "row i of every array belongs to the dataset's global frame `index` i",
                "dataset": spec.repo_id,
                "generator": spec.generator,
                **spec.gt_attrs,
            }
        )
        self.offset = 0

    def append(self, episode: int, item: Item) -> None:
        s, e = self.offset, self.offset + len(item.masks)
        self.arrays["masks"][s:e] = item.masks
        self.arrays["episode_index"][s:e] = episode
        for k, v in item.extra.items():
            self.arrays[k][s:e] = v
        self.offset = e


class SheetSampler:
    """Keeps a few evenly spread (image, mask) pairs per episode for the contact sheet."""

    def __init__(self, n_episodes: int, total: int = 18):
        self.per_ep = max(1, -(-total // n_episodes))
        self.total = total
        self.samples: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, item: Item) -> None:
        for f in np.unique(np.linspace(0, len(item.images) - 1, self.per_ep).astype(int)):
            self.samples.append((item.images[f], item.masks[f]))

    def write(self, path: Path, names: dict[int, str], title: str) -> Path:
        from pipeline.builtin.render import contact_sheet

        pick = np.unique(
            np.linspace(0, len(self.samples) - 1, min(self.total, len(self.samples))).astype(int)
        )
        return contact_sheet(
            path, [self.samples[i][0] for i in pick], [self.samples[i][1] for i in pick], names, title
        )


def write_lerobot(stage: Path, spec: Spec, paths: list[Path], progress: bool) -> int:
    """LeRobot v3.0 dataset (lerobot's own writer) + GT sidecar + contact sheet into `stage`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    lengths = item_lengths(paths)
    ds = LeRobotDataset.create(
        spec.repo_id,
        fps=spec.fps,
        features=lerobot_features(spec),
        root=stage,
        robot_type=spec.robot_type,
        use_videos=False,
    )
    gt = None
    sheet = SheetSampler(len(paths))
    for ep, path in enumerate(tqdm(paths, desc=f"{spec.generator}: write", unit="ep", disable=not progress)):
        item = load_item(path)
        for f in range(len(item.images)):
            ds.add_frame(
                {
                    CAMERA_KEY: item.images[f],
                    STATE_KEY: item.states[f].astype(np.float32),
                    ACTION_KEY: item.actions[f].astype(np.float32),
                    "task": item.task,
                }
            )
        ds.save_episode()
        if gt is None:
            gt = GroundTruthWriter(stage / GT_STORE, spec, sum(lengths), item)
        gt.append(ep, item)
        sheet.add(item)
    ds.finalize()
    # lerobot stages PNGs under images/ and embeds them in the parquet files on save_episode
    shutil.rmtree(stage / "images", ignore_errors=True)
    sheet.write(
        stage / CONTACT_SHEET,
        spec.gt_names,
        f"{spec.generator}: {len(paths)} episodes, {sum(lengths)} frames (top: image, below: GT ids)",
    )
    return sum(lengths)
