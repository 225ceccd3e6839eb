"""`soft eval-seg`: segmentation against ground truth, like the paper's Table I.

The pipeline is brought up to date on the dataset's store first (the same
`pipeline.engine.runner.run` as `soft features`, so an up-to-date store costs
nothing). The evaluation split is then `frames` (default 320, as in the paper)
frames evenly spaced over the store's frames that background did not fit on (its
reference frames, recorded in ``background/fit/reference_frames``, are never scored;
every remaining frame when fewer). Each method's labels on those
frames are scored against ``ground_truth/masks`` with `pipeline.eval.metrics` at the
ground truth's resolution (patch labels upsampled by nearest patch centre):

    SOFT            refine/masks   (patch clusters refined by the dense CRF)
    SOFT-patch      cluster/labels (the spectral clusters before the CRF)
    SOFT-track      track/labels   (the clusters as episode-wide tracks, co-moving fragments merged)
    SOFT tracked    refine/masks with each cluster's track id (the CRF masks, tracked)
    ODIN            odin/labels    (k-means of last-layer keys)
    ODIN + CRF      the same labels through SOFT's CRF (refine's parameters)
    MaskCut         maskcut/labels (iterative normalised cuts)
    MaskCut + CRF   likewise
    MaskCut + its own CRF
                    MaskCut's own refinement (CutLER's crf.py): refine's widths at
                    MaskCut's 480-px frame scale, and its colour std 5 (refine's is 10)

and, unless ``calibration=False``, the rows of `pipeline.eval.seg_calibration` (oracle k,
oracle foreground, the patch-resolution ceiling).

Ground truth: built-in datasets label scene furniture (table, walls, floor) 0;
`background_ids` maps further ids to 0 for datasets with other conventions.

Metrics: ARI over all pixels, FG-ARI over ground-truth foreground pixels, MSC
(unweighted mean segmentation covering, background a segment too), FG-MSC
(Genesis: objects only, each against the whole predicted segment) and fragmentation
(predicted segments per ground-truth object); mean over frames with its standard
error. The paper's Table I "ARI" is FG-ARI and its "MSC" is FG-MSC.

Over time, on `video_episodes` episodes evenly spaced over the store, every frame at
`VIDEO_SIZE` px: temporal consistency (the share of consecutive frame pairs in which an
object keeps its id, with a binomial standard error) and video FG-ARI (FG-ARI over a
whole episode's pixels, mean over episodes). Every frame of those episodes is used,
reference frames included, since a pair needs both frames.

`merge_ids` scores ground-truth ids as one object (the gripper with the arm, for
datasets that label them together). Writes ``seg.csv``, ``seg_objects.csv``,
``seg_video.csv`` and ``seg.png`` under ``data/eval/<dataset>/``.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.core.errors import ConfigError
from pipeline.engine.tables import aligned
from pipeline.eval.common import dataset_gt_names, up_to_date_store
from pipeline.eval.metrics import (
    frame_scores,
    object_ious,
    temporal_consistency,
    upsample_labels,
    video_fg_ari,
)
from pipeline.eval.seg_background import SceneKeep, plot_scene_scores, scene_keep
from schemas.specs import GROUND_TRUTH, SEGMENTATIONS
from stages.track import tracked_masks

METHODS: tuple[tuple[str, str], ...] = tuple(SEGMENTATIONS.items())
TRACKED = ("SOFT tracked", "refine/masks+track/labels")  # the CRF masks with track ids
# Baselines also scored after a CRF: (row name, patch-label array, MaskCut's own CRF rather than
# SOFT's). MaskCut runs its CRF on 480-px frames with a narrower colour std, so that is a row too.
CRF_BASELINES: tuple[tuple[str, str, bool], ...] = (
    ("ODIN + CRF", "odin/labels", False),
    ("MaskCut + CRF", "maskcut/labels", False),
    ("MaskCut + its own CRF", "maskcut/labels", True),
)
SEGMENTATION_FITS = ("background",)  # fitted stages whose reference frames are never scored
PAPER_COLUMNS = "the paper's Table I ARI is FG-ARI here and its MSC is FG-MSC (Genesis)"
METRICS: tuple[str, ...] = ("ari", "fg_ari", "msc", "fg_msc", "fragmentation")
BOUNDED = ("ari", "fg_ari", "msc", "fg_msc")  # in [-1, 1]; fragmentation counts segments (>= 1)
METRIC_TITLES = {"ari": "ARI", "fg_ari": "FG-ARI", "msc": "MSC", "fg_msc": "FG-MSC", "fragmentation": "frag"}
DEFAULT_VIDEO_EPISODES = 6
VIDEO_SIZE = 64  # px: the fixed mask resolution of the video metrics
GT = GROUND_TRUTH
DEFAULT_FRAMES = 320
EVAL_DIR = Path("data/eval")


@dataclass
class MethodScore:
    method: str
    array: str
    mean: dict[str, float]
    sem: dict[str, float]
    n_frames: int
    calibration: bool = False
    objects: dict[int, tuple[float, int]] = field(default_factory=dict)  # GT id -> (mean best IoU, frames)


@dataclass
class VideoScore:
    """A method over whole episodes: ids that hold from frame to frame."""

    method: str
    kept: int  # consecutive frame pairs in which an object kept its id
    pairs: int
    video_fg_ari: list[float]  # one per episode
    n_frames: int

    @property
    def consistency(self) -> tuple[float, float]:
        """(fraction kept, binomial standard error)."""
        if self.pairs == 0:
            return float("nan"), float("nan")
        q = self.kept / self.pairs
        return q, float(np.sqrt(q * (1 - q) / self.pairs))

    @property
    def video_ari(self) -> tuple[float, float]:
        v = np.array([x for x in self.video_fg_ari if np.isfinite(x)])
        if v.size == 0:
            return float("nan"), float("nan")
        return float(v.mean()), float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")


@dataclass
class SegReport:
    dataset: str
    store: Path
    frames: np.ndarray
    scores: list[MethodScore]
    missing: list[str] = field(default_factory=list)  # methods whose arrays the store lacks, and why
    seconds_pipeline: float = 0.0
    seconds_scoring: float = 0.0
    gt_names: dict[int, str] = field(default_factory=dict)
    video: list[VideoScore] = field(default_factory=list)
    video_episodes: list[int] = field(default_factory=list)
    background: list[SceneKeep] = field(default_factory=list)

    def video_table(self) -> str:
        if not self.video:
            return ""
        head = ["over time", "temporal consistency", "video FG-ARI", "pairs", "frames"]
        rows = [head]
        for v in self.video:
            (c, ce), (a, ae) = v.consistency, v.video_ari
            rows.append(
                [v.method, f"{c:.3f} ± {ce:.3f}", f"{a:.3f} ± {ae:.3f}", str(v.pairs), str(v.n_frames)]
            )
        return "\n".join(
            [
                f"Over time: every frame of {len(self.video_episodes)} episodes at {VIDEO_SIZE} px "
                "(mean ± standard error; consistency: share of consecutive pairs an object keeps its id)",
                *aligned(rows),
            ]
        )

    def object_table(self) -> str:
        """Per ground-truth object, each method's mean best IoU: which objects a method finds."""
        ids = sorted({i for s in self.scores for i in s.objects})
        shown = [s for s in self.scores if not s.calibration and s.objects]
        if not ids or not shown:
            return ""
        head = ["object IoU (FG-MSC terms)", *(self.gt_names.get(i, f"id {i}") for i in ids)]
        rows = [head] + [
            [s.method, *(f"{s.objects[i][0]:.2f}" if i in s.objects else "-" for i in ids)] for s in shown
        ]
        return "\n".join(aligned(rows))

    def table(self) -> str:
        head = ["method", *(METRIC_TITLES[m] for m in METRICS)]
        rows = [head]
        for i, s in enumerate(self.scores):
            if s.calibration and (i == 0 or not self.scores[i - 1].calibration):
                rows.append(["calibration (oracles):", *([""] * len(METRICS))])
            rows.append([s.method, *(_cell(s.mean[m], s.sem[m]) for m in METRICS)])
        lines = [
            f"Segmentation, {self.dataset}: {len(self.frames)} frames evenly spaced over the store, "
            "reference frames excluded (mean ± standard error)",
            *aligned(rows),
            PAPER_COLUMNS,
        ]
        objects = self.object_table()
        if objects:
            lines += ["", objects]
        video = self.video_table()
        if video:
            lines += ["", video]
        if self.background:
            lines += ["", *(b.line() for b in self.background)]
        lines += [f"not scored: {m}" for m in self.missing]
        lines.append(
            f"wall time: pipeline {self.seconds_pipeline:.1f} s, scoring {self.seconds_scoring:.1f} s, "
            f"total {self.seconds_pipeline + self.seconds_scoring:.1f} s"
        )
        return "\n".join(lines)


def eval_frames(n_frames: int, n: int = DEFAULT_FRAMES, exclude: Sequence[int] = ()) -> np.ndarray:
    """`n` global frame indices evenly spaced over the frames not in `exclude` (all of them when fewer)."""
    if n < 1:
        raise ConfigError(f"--frames must be >= 1, got {n}")
    if n_frames == 0:
        raise ConfigError("the store has no frames")
    pool = np.setdiff1d(np.arange(n_frames), np.asarray(exclude, dtype=np.int64))
    if pool.size == 0:
        raise ConfigError(f"all {n_frames} frames of the store are reference frames; none is left to score")
    return evenly_spaced(pool, n)


def evenly_spaced(pool: np.ndarray, n: int) -> np.ndarray:
    """`n` items evenly spaced over `pool`, first and last included (all of them when fewer)."""
    pick = np.linspace(0, pool.size - 1, min(n, pool.size)).round().astype(np.int64)
    return np.unique(pool[pick])


TRACK_INPUTS = frozenset({"refine/masks", "cluster/labels", "track/labels"})


def tracked_prediction(arrays: dict[str, np.ndarray]) -> np.ndarray | None:
    """The "SOFT tracked" labels (CRF masks with track ids) from loaded arrays; None without tracks."""
    if not arrays.keys() >= TRACK_INPUTS:
        return None
    return tracked_masks(arrays["refine/masks"], arrays["cluster/labels"], arrays["track/labels"])


def reference_frames(store_path: Path, stages: Sequence[str] = SEGMENTATION_FITS) -> np.ndarray:
    """The frames the segmentation stages fitted on (`<stage>/fit/reference_frames`).

    Only stages that shape the scored labels count: background's reference frames
    are the demonstrations it learnt the background from. bind's reference episode
    orders slots and changes no label, so its frames are scored.
    """
    from pipeline.engine.tasks import FIT_GROUP, REFERENCE_FRAMES
    from pipeline.store import open_store

    store, found = open_store(store_path), []
    for stage in stages:
        path = f"{stage}/{FIT_GROUP}/{REFERENCE_FRAMES}"
        try:
            found.append(store.read_arrays([path])[path].astype(np.int64))
        except KeyError:
            continue
    return np.unique(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)


def map_background(
    gt: np.ndarray, background_ids: Sequence[int], merge_ids: Sequence[Sequence[int]] = ()
) -> np.ndarray:
    """Ground truth with the ids in `background_ids` set to 0 and each group of `merge_ids` made its
    first id (``[(4, 3)]``: the gripper 3 scored as part of the arm 4)."""
    if not len(background_ids) and not merge_ids:
        return gt
    out = np.where(np.isin(gt, np.asarray(background_ids, dtype=np.int64)), 0, gt) if background_ids else gt
    for group in merge_ids:
        out = np.where(np.isin(out, np.asarray(group[1:], dtype=np.int64)), group[0], out)
    return np.asarray(out).astype(gt.dtype)


def _cell(mean: float, sem: float) -> str:
    """mean ± SE; a metric defined on no frame is '-', on one frame has no SE (fragmentation is
    defined only where some segment lies mostly on an object)."""
    if not np.isfinite(mean):
        return "-"
    return f"{mean:.3f} ± {sem:.3f}" if np.isfinite(sem) else f"{mean:.3f} (1 frame)"


def _score(method: str, array: str, gt: np.ndarray, pred: np.ndarray, calibration: bool) -> MethodScore:
    per, found = [], {}
    for g, p in zip(gt, pred):
        p = p if p.shape == g.shape else upsample_labels(p, g.shape)  # once, for both scorings
        per.append(frame_scores(g, p))
        for i, iou in object_ious(g, p).items():
            found.setdefault(i, []).append(iou)
    mean, sem = {}, {}
    for m in METRICS:
        v = np.array([r[m] for r in per], dtype=np.float64)
        v = v[np.isfinite(v)]
        mean[m] = float(v.mean()) if v.size else float("nan")
        sem[m] = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")
    objects = {i: (float(np.mean(v)), len(v)) for i, v in sorted(found.items())}
    return MethodScore(method, array, mean, sem, len(gt), calibration, objects)


def score_store(
    store_path: Path | str,
    n: int = DEFAULT_FRAMES,
    methods: Sequence[tuple[str, str]] = METHODS,
    *,
    background_ids: Sequence[int] = (),
    merge_ids: Sequence[Sequence[int]] = (),
    params: Callable[[str], object] | None = None,
    calibration: bool = False,
) -> tuple[np.ndarray, list[MethodScore], list[str]]:
    """Score every method's labels on the evaluation frames of a finished store.

    `params(stage)` gives the run's stage parameters; with it the baselines are also
    scored through SOFT's CRF, and with `calibration` the oracle rows are added.
    """
    from pipeline.consumers.loader import FeatureStore, LoaderError

    fs = FeatureStore(store_path)
    present = set(fs.present_arrays())
    if GT not in present:
        raise ConfigError(
            f"{fs.path}: no ground-truth masks ({GT}); segmentation needs a dataset with GT, e.g. "
            "mw_hammer, sim_pickupcup, shapestacks_sim, mw_hammer_mcap"
        )
    rows = eval_frames(fs.n_frames, n, reference_frames(fs.path))
    gt = map_background(fs.rows(GT, rows), background_ids, merge_ids)
    scores, missing, stored = [], [], {}
    for method, name in methods:
        try:
            fs.array_name(name)
        except LoaderError as e:
            missing.append(f"{method} ({name}): {str(e).split(': ', 1)[-1]}")
            continue
        stored[name] = fs.rows(name, rows)
        scores.append(_score(method, name, gt, stored[name], False))
    tracked = tracked_prediction(stored)
    if tracked is not None:
        scores.insert(1, _score(*TRACKED, gt, tracked, False))
    if params is None:
        return rows, scores, missing
    from pipeline.eval import seg_calibration as cal

    images = fs.rows("frames/image", rows)
    soft_crf = params("refine")
    maskcut_crf = cal.maskcut_own_crf(soft_crf, *images.shape[1:3])
    for method, name, own_crf in CRF_BASELINES:
        if name in stored:
            p = maskcut_crf if own_crf else soft_crf
            masks = cal.crf_masks(images, stored[name].astype(np.int64), p)
            scores.append(_score(method, name, gt, masks, False))
    if calibration:
        grid = tuple(int(v) for v in fs.rows("attend/grid_shape", rows[:1])[0])
        n_patches = grid[0] * grid[1]
        keep = (
            fs.rows("background/keep", rows)
            if "background/keep" in present
            else np.ones((rows.size, n_patches), dtype=bool)
        )
        inputs = cal.Inputs(
            images=images,
            rollout=fs.rows("attend/rollout", rows) if "attend/rollout" in present else None,
            feats=fs.rows("attend/feats", rows),
            keys=fs.rows("attend/keys", rows),
            keep=np.asarray(keep, dtype=bool),
            grid=grid,
        )
        truth = cal.patch_truth(gt, grid)
        for method, labels in cal.calibration_rows(inputs, truth, params):
            scores.append(_score(method, "(oracle)", gt, labels, True))
    return rows, scores, missing


def background_kept(
    store_path: Path | str,
    rows: np.ndarray,
    *,
    background_ids: Sequence[int] = (),
    merge_ids: Sequence[Sequence[int]] = (),
) -> list[SceneKeep]:
    """What background removal kept of the object and furniture patches of the scored frames, per
    scene (pipeline.eval.seg_background); empty when the store has no background stage."""
    from pipeline.consumers.loader import FeatureStore, LoaderError
    from pipeline.eval.seg_calibration import patch_truth

    fs = FeatureStore(store_path)
    try:
        arrays = {n: fs.rows(n, rows) for n in ("background/keep", "background/score", "attend/grid_shape")}
        thresholds = fs.store.read_arrays(["background/fit/threshold"])["background/fit/threshold"]
    except (LoaderError, KeyError):
        return []
    try:
        scene = fs.rows("background/scene", rows)
    except (LoaderError, KeyError):
        scene = np.zeros(rows.size, np.int16)
    grid = tuple(int(v) for v in arrays["attend/grid_shape"][0])
    gt = map_background(fs.rows(GT, rows), background_ids, merge_ids)
    fg = patch_truth(gt, grid).fg_fraction.reshape(rows.size, -1)
    return scene_keep(
        fg, arrays["background/keep"], arrays["background/score"], scene, np.asarray(thresholds).reshape(-1)
    )


def video_episodes(episode_from: np.ndarray, episode_to: np.ndarray, n: int) -> np.ndarray:
    """Up to `n` store positions of episodes with at least two frames, evenly spaced over the store."""
    long = np.flatnonzero(np.asarray(episode_to) - np.asarray(episode_from) >= 2)
    if long.size == 0 or n < 1:
        return np.zeros(0, dtype=np.int64)
    return evenly_spaced(long, n)


def score_video(
    store_path: Path | str,
    n_episodes: int = DEFAULT_VIDEO_EPISODES,
    methods: Sequence[tuple[str, str]] = METHODS,
    *,
    background_ids: Sequence[int] = (),
    merge_ids: Sequence[Sequence[int]] = (),
) -> tuple[list[int], list[VideoScore]]:
    """Temporal consistency and video FG-ARI of each method over whole episodes (module doc)."""
    from pipeline.consumers.loader import FeatureStore, LoaderError

    fs = FeatureStore(store_path)
    ep = fs.episode_ids, fs.episode_from, fs.episode_to
    chosen = video_episodes(ep[1], ep[2], n_episodes)
    present = []
    for method, name in methods:
        try:
            fs.array_name(name)
            present.append((method, name))
        except LoaderError:
            continue
    names = {n for _, n in present}
    if names >= TRACK_INPUTS:
        present.insert(1, TRACKED)
    scores = {m: VideoScore(m, 0, 0, [], 0) for m, _ in present}
    size = (VIDEO_SIZE, VIDEO_SIZE)
    for e in chosen:
        rows = np.arange(int(ep[1][e]), int(ep[2][e]))
        gt = upsample_labels(map_background(fs.rows(GT, rows), background_ids, merge_ids), size)
        arrays = {n: fs.rows(n, rows) for n in names}
        for method, name in present:
            pred = tracked_prediction(arrays) if (method, name) == TRACKED else arrays[name]
            pred = upsample_labels(np.asarray(pred), size)
            kept, pairs = temporal_consistency(gt, pred)
            v = scores[method]
            v.kept, v.pairs, v.n_frames = v.kept + kept, v.pairs + pairs, v.n_frames + rows.size
            v.video_fg_ari.append(video_fg_ari(gt, pred))
    return [int(ep[0][e]) for e in chosen], list(scores.values())


def write_outputs(report: SegReport, out_dir: Path) -> tuple[Path, Path]:
    """seg.csv (one row per method) and seg.png (grouped bars with standard errors)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / "seg.csv", out_dir / "seg.png"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["dataset", "method", "array", "frames", "calibration", *METRICS, *(f"{m}_sem" for m in METRICS)]
        )
        for s in report.scores:
            w.writerow(
                [report.dataset, s.method, s.array, s.n_frames, int(s.calibration)]
                + [f"{s.mean[m]:.4f}" for m in METRICS]
                + [f"{s.sem[m]:.4f}" for m in METRICS]
            )
    with (out_dir / "seg_video.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                *("dataset", "method", "episodes", "frames", "pairs"),
                *("consistency", "consistency_sem", "video_fg_ari", "video_fg_ari_sem"),
            ]
        )
        for v in report.video:
            (c, ce), (a, ae) = v.consistency, v.video_ari
            w.writerow(
                [
                    *(report.dataset, v.method, len(report.video_episodes), v.n_frames, v.pairs),
                    *(f"{x:.4f}" for x in (c, ce, a, ae)),
                ]
            )
    with (out_dir / "seg_objects.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["dataset", "method", "object_id", "object", "frames", "mean_best_iou"])
        for s in report.scores:
            for i, (iou, n) in s.objects.items():
                w.writerow([report.dataset, s.method, i, report.gt_names.get(i, ""), n, f"{iou:.4f}"])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [s for s in report.scores if not s.calibration]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.8 / max(1, len(shown))
    x = np.arange(len(BOUNDED))
    for i, s in enumerate(shown):
        ax.bar(
            x + i * width,
            [s.mean[m] for m in BOUNDED],
            width,
            yerr=[0 if np.isnan(s.sem[m]) else s.sem[m] for m in BOUNDED],
            label=s.method,
            capsize=2,
        )
    ax.set_xticks(x + width * (len(shown) - 1) / 2, [METRIC_TITLES[m] for m in BOUNDED])
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.0)
    ax.set_title(f"{report.dataset}: segmentation ({len(report.frames)} frames)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return csv_path, png_path


def eval_seg(
    dataset: str,
    *,
    store: Path | None = None,
    frames: int = DEFAULT_FRAMES,
    overrides: Sequence[str] = (),
    out_dir: Path | None = None,
    scheduler: str = "threads",
    progress: bool = True,
    echo: Callable[[str], None] = print,
    background_ids: Sequence[int] = (),
    merge_ids: Sequence[Sequence[int]] = (),
    calibration: bool = True,
    video_episodes: int = DEFAULT_VIDEO_EPISODES,
) -> SegReport:
    """Run the pipeline on `dataset`'s store, score its segmentations, write CSV and plot."""
    from pipeline.engine.config import build_config
    from pipeline.engine.registry import all_stages

    t0 = time.perf_counter()
    config = build_config(dataset, list(all_stages()), list(overrides))
    # the CRF baselines read frames/image, the calibration rows the backbone's tensors
    store = up_to_date_store(
        config,
        store,
        scheduler=scheduler,
        progress=progress,
        echo=echo,
        retention="all" if calibration else "compact",
    )
    t1 = time.perf_counter()
    rows, scores, missing = score_store(
        store,
        frames,
        background_ids=background_ids,
        merge_ids=merge_ids,
        params=config.params,
        calibration=calibration,
    )
    background = background_kept(store, rows, background_ids=background_ids, merge_ids=merge_ids)
    episodes, video = score_video(store, video_episodes, background_ids=background_ids, merge_ids=merge_ids)
    report = SegReport(
        dataset,
        store,
        rows,
        scores,
        missing,
        t1 - t0,
        time.perf_counter() - t1,
        dataset_gt_names(config),
        video,
        episodes,
        background,
    )
    out = out_dir or EVAL_DIR / dataset
    csv_path, png_path = write_outputs(report, out)
    if background:
        plot_scene_scores(
            background, f"{dataset}: background scores of the scored frames", out / "seg_background.png"
        )
    echo(report.table())
    echo(f"wrote {csv_path} and {png_path}")
    return report
