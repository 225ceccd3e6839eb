"""`soft eval-seg`: segmentation against ground truth, like the paper's Table I.

The pipeline is brought up to date on the dataset's store first (the same
`pipeline.runner.run` as `soft features`, so an up-to-date store costs
nothing). The evaluation split is then `frames` (default 320, as in the paper)
frames evenly spaced over the whole store (``linspace(0, F-1, n)`` rounded;
every frame when the store has fewer). Each method's labels on those frames are
scored against ``ground_truth/masks`` with `pipeline.metrics` at the ground
truth's resolution (patch labels upsampled by nearest patch centre):

    SOFT          refine/masks   (patch clusters refined by the dense CRF)
    SOFT-patch    cluster/labels (the spectral clusters before the CRF)
    ODIN          odin/labels    (k-means of last-layer keys)
    MaskCut       maskcut/labels (iterative normalised cuts)

Metrics: ARI over all pixels, FG-ARI over ground-truth foreground pixels, MSC
(unweighted mean segmentation covering) and FG-MSC (background pixels left
out); mean over frames with its standard error. Writes ``seg.csv`` and
``seg.png`` under ``data/eval/<dataset>/``.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import ConfigError
from pipeline.metrics import frame_scores

METHODS: tuple[tuple[str, str], ...] = (
    ("SOFT", "refine/masks"),
    ("SOFT-patch", "cluster/labels"),
    ("ODIN", "odin/labels"),
    ("MaskCut", "maskcut/labels"),
)
METRICS: tuple[str, ...] = ("ari", "fg_ari", "msc", "fg_msc")
METRIC_TITLES = {"ari": "ARI", "fg_ari": "FG-ARI", "msc": "MSC", "fg_msc": "FG-MSC"}
GT = "ground_truth/masks"
DEFAULT_FRAMES = 320
EVAL_DIR = Path("data/eval")


@dataclass
class MethodScore:
    method: str
    array: str
    mean: dict[str, float]
    sem: dict[str, float]
    n_frames: int


@dataclass
class SegReport:
    dataset: str
    store: Path
    frames: np.ndarray
    scores: list[MethodScore]
    missing: list[str] = field(default_factory=list)  # methods whose arrays the store lacks, and why
    seconds_pipeline: float = 0.0
    seconds_scoring: float = 0.0

    def table(self) -> str:
        head = ["method", *(METRIC_TITLES[m] for m in METRICS)]
        rows = [head]
        for s in self.scores:
            rows.append([s.method, *(f"{s.mean[m]:.3f} ± {s.sem[m]:.3f}" for m in METRICS)])
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines = [f"Segmentation, {self.dataset}: {len(self.frames)} frames evenly spaced over the store"]
        lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
        lines.insert(2, "  ".join("-" * w for w in widths))
        lines += [f"not scored: {m}" for m in self.missing]
        lines.append(
            f"wall time: pipeline {self.seconds_pipeline:.1f} s, scoring {self.seconds_scoring:.1f} s, "
            f"total {self.seconds_pipeline + self.seconds_scoring:.1f} s"
        )
        return "\n".join(lines)


def eval_frames(n_frames: int, n: int = DEFAULT_FRAMES) -> np.ndarray:
    """`n` global frame indices evenly spaced over `n_frames` (all of them when fewer)."""
    if n < 1:
        raise ConfigError(f"--frames must be >= 1, got {n}")
    if n_frames == 0:
        raise ConfigError("the store has no frames")
    return np.unique(np.linspace(0, n_frames - 1, min(n, n_frames)).round().astype(np.int64))


def _read_rows(store_path: Path, name: str, rows: np.ndarray) -> np.ndarray:
    import zarr

    return zarr.open_group(str(store_path), mode="r")[name].get_orthogonal_selection((rows,))


def score_store(
    store_path: Path | str, n: int = DEFAULT_FRAMES, methods: Sequence[tuple[str, str]] = METHODS
) -> tuple[np.ndarray, list[MethodScore], list[str]]:
    """Score every method's labels on the evaluation frames of a finished store."""
    from pipeline.loader import FeatureStore, LoaderError

    fs = FeatureStore(store_path)
    present = set(fs.present_arrays())
    if GT not in present:
        raise ConfigError(
            f"{fs.path}: no ground-truth masks ({GT}); segmentation needs a dataset with GT, e.g. "
            "mw_hammer, sim_pickupcup, shapestacks_sim, mw_hammer_mcap"
        )
    rows = eval_frames(fs.n_frames, n)
    gt = _read_rows(fs.path, GT, rows)
    scores, missing = [], []
    for method, name in methods:
        try:
            fs.array_name(name)
        except LoaderError as e:
            missing.append(f"{method} ({name}): {str(e).split(': ', 1)[-1]}")
            continue
        pred = _read_rows(fs.path, name, rows)
        per = [frame_scores(g, p) for g, p in zip(gt, pred)]
        mean, sem = {}, {}
        for m in METRICS:
            v = np.array([r[m] for r in per], dtype=np.float64)
            v = v[np.isfinite(v)]
            mean[m] = float(v.mean()) if v.size else float("nan")
            sem[m] = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")
        scores.append(MethodScore(method, name, mean, sem, len(rows)))
    return rows, scores, missing


def write_outputs(report: SegReport, out_dir: Path) -> tuple[Path, Path]:
    """seg.csv (one row per method) and seg.png (grouped bars with standard errors)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / "seg.csv", out_dir / "seg.png"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["dataset", "method", "array", "frames", *METRICS, *(f"{m}_sem" for m in METRICS)])
        for s in report.scores:
            w.writerow(
                [report.dataset, s.method, s.array, s.n_frames]
                + [f"{s.mean[m]:.4f}" for m in METRICS]
                + [f"{s.sem[m]:.4f}" for m in METRICS]
            )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.8 / max(1, len(report.scores))
    x = np.arange(len(METRICS))
    for i, s in enumerate(report.scores):
        ax.bar(
            x + i * width,
            [s.mean[m] for m in METRICS],
            width,
            yerr=[0 if np.isnan(s.sem[m]) else s.sem[m] for m in METRICS],
            label=s.method,
            capsize=2,
        )
    ax.set_xticks(x + width * (len(report.scores) - 1) / 2, [METRIC_TITLES[m] for m in METRICS])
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
) -> SegReport:
    """Run the pipeline on `dataset`'s store, score its segmentations, write CSV and plot."""
    from pipeline.cli import default_store
    from pipeline.config import build_config
    from pipeline.dataset_source import open_source
    from pipeline.registry import all_stages
    from pipeline.runner import run

    t0 = time.perf_counter()
    config = build_config(dataset, list(all_stages()), list(overrides))
    store = Path(store) if store else default_store(dataset)
    source = open_source(config.dataset, progress=progress)
    run(config, store, source, scheduler=scheduler, progress=progress, echo=echo)
    t1 = time.perf_counter()
    rows, scores, missing = score_store(store, frames)
    report = SegReport(dataset, store, rows, scores, missing, t1 - t0, time.perf_counter() - t1)
    csv_path, png_path = write_outputs(report, out_dir or EVAL_DIR / dataset)
    echo(report.table())
    echo(f"wrote {csv_path} and {png_path}")
    return report
