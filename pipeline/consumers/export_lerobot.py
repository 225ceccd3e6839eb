"""Export a store's feature sets into a copy of its source LeRobot dataset.

The copy is made by lerobot's own dataset tools (`delete_episodes` when the
store holds only some of the source's episodes, then `add_features`), so
videos, tasks and metadata stay lerobot's and `LeRobotDataset` (and its
policies) read the features like any other per-frame feature. Each feature set
becomes `observation.<name>` ("soft" -> `observation.soft`, "describe/slots" ->
`observation.describe.slots`); rows with more than one axis are flattened.
Global statistics of the new features are added to meta/stats.json, so
lerobot's normalisation works on them.

Rows are matched by (episode_index, frame_index), not by position, so the
export is right whatever order lerobot's parquet files hold the frames in.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.consumers.loader import FEATURE_SETS, FeatureStore, LoaderError, resolve
from pipeline.sources.lerobot import offline_hub


def feature_key(feature: str) -> str:
    """LeRobot feature name of a feature set ("soft" -> observation.soft, "a/b" -> observation.a.b)."""
    name = feature if feature in FEATURE_SETS else resolve(feature)
    return "observation." + name.replace("/", ".")


def source_dataset(fs: FeatureStore) -> tuple[Path, str]:
    """(root, repo_id) of the LeRobot dataset the store was built from; LoaderError for other sources."""
    entry = (fs.attrs.get("config") or {}).get("dataset") or {}
    kind = entry.get("kind")
    if kind == "builtin":
        kind = entry.get("source", "lerobot")
    if kind != "lerobot":
        raise LoaderError(
            f"{fs.path}: export-lerobot needs a store built from a LeRobot dataset; dataset "
            f"{entry.get('name')!r} is of kind {kind!r}"
        )
    if not entry.get("root"):
        raise LoaderError(
            f"{fs.path}: the store's config.dataset names no local root for {entry.get('name')!r}"
        )
    root = Path(entry["root"]).expanduser()
    if not (root / "meta" / "info.json").exists():
        raise LoaderError(
            f"{fs.path}: source dataset {entry.get('name')!r} not found at {root} (relative roots are "
            f"resolved against the current directory: run from where `soft features` ran)"
        )
    return root, str(entry.get("repo_id") or f"local/{entry.get('name', 'dataset')}")


def _open_lerobot(root: Path, repo_id: str):
    offline_hub()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        return LeRobotDataset(repo_id, root=root)
    except Exception as e:  # v2.1 datasets, broken metadata: lerobot's message, with the path
        raise LoaderError(f"{root}: lerobot cannot open the source dataset ({type(e).__name__}: {e})") from e


def _source_rows(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """(episode_index, frame_index) of every row, in the order add_features walks the data files."""
    import pandas as pd

    files = sorted((root / "data").glob("*/*.parquet"))
    eps, frames = [], []
    for f in files:
        df = pd.read_parquet(f, columns=["episode_index", "frame_index"]).reset_index(drop=True)
        eps.append(df["episode_index"].to_numpy(np.int64))
        frames.append(df["frame_index"].to_numpy(np.int64))
    if not files:
        raise LoaderError(f"{root}/data: no parquet files")
    return np.concatenate(eps), np.concatenate(frames)


def _align(fs: FeatureStore, episode: np.ndarray, frame: np.ndarray, where: Path) -> np.ndarray:
    """Store frame of each source row (episode ids are the source's); LoaderError naming a missing one."""
    st_ep = fs._reader(["frames/episode_index"]).slice("frames/episode_index", 0, fs.n_frames)
    st_fr = fs._reader(["frames/frame_index"]).slice("frames/frame_index", 0, fs.n_frames)
    big = int(max(st_fr.max(initial=0), frame.max(initial=0))) + 1
    keys = st_ep * big + st_fr
    order = np.argsort(keys, kind="stable")
    want = episode * big + frame
    pos = np.clip(np.searchsorted(keys[order], want), 0, len(keys) - 1)
    found = keys[order][pos] == want
    if not found.all():
        k = int(np.flatnonzero(~found)[0])
        raise LoaderError(
            f"{where}: episode {episode[k]} frame {frame[k]} has no row in store {fs.path} "
            f"({int((~found).sum())} source frames missing); rebuild the store over the whole dataset"
        )
    return order[pos]


def export_lerobot(
    store: str | Path,
    out: str | Path,
    features: Sequence[str] = ("soft",),
    *,
    repo_id: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the source dataset plus `features` to `out`; return `out`."""
    offline_hub()
    from lerobot.datasets.compute_stats import get_feature_stats
    from lerobot.datasets.dataset_tools import add_features, delete_episodes
    from lerobot.datasets.io_utils import load_stats, write_stats

    fs = FeatureStore(store)
    names = {f: fs.array_name(f) for f in features}  # LoaderError listing the present ones
    if not names:
        raise LoaderError("export-lerobot: no feature sets given")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise LoaderError(f"{out} exists and is not empty; pass --overwrite or another --out")
        if not (out / "meta" / "info.json").exists():
            raise LoaderError(f"{out} is not a LeRobot dataset; refusing to overwrite it")
        shutil.rmtree(out)
    root, src_repo = source_dataset(fs)
    repo_id = repo_id or f"{src_repo}_soft"
    src = _open_lerobot(root, src_repo)
    tmp = None
    unused = sorted(set(range(src.meta.total_episodes)) - set(fs.episode_ids.tolist()))
    renumber = {int(e): int(e) for e in fs.episode_ids}
    if unused:  # the store left episodes out (dataset option `episodes`, --on-error skip)
        tmp = out.with_name(out.name + ".soft-tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        src = delete_episodes(src, unused, output_dir=tmp, repo_id=repo_id)
        kept = sorted(set(range(src.meta.total_episodes + len(unused))) - set(unused))
        renumber = {old: new for new, old in enumerate(kept)}
    try:
        ep, fr = _source_rows(Path(src.root))
        back = {new: old for old, new in renumber.items()}
        rows = _align(fs, np.array([back[int(e)] for e in ep], dtype=np.int64), fr, Path(src.root))
        new_feats, stats = {}, {}
        for feature in names:
            values = fs.array(feature)[rows]
            values = values.reshape(len(values), -1)
            if values.dtype.kind == "f":
                values = values.astype(np.float32)
            info = {"dtype": str(values.dtype), "shape": [int(values.shape[1])], "names": None}
            key = feature_key(feature)
            new_feats[key] = (values, info)
            stats[key] = get_feature_stats(values.astype(np.float64), axis=0, keepdims=False)
        add_features(src, new_feats, output_dir=out, repo_id=repo_id)
        write_stats({**(load_stats(out) or {}), **stats}, out)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return out
