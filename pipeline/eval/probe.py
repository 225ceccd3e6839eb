"""`soft eval-probe`: what each feature set knows, in seconds, before hours of rollouts.

Two linear read-outs per feature set, each scored on demonstrations it was not fitted
on (episode-wise K-fold, K = min(5, episodes)):

- **action**: ridge regression feature -> action, alone and with the proprioceptive
  state appended (``+state``), as held-out R² (1 - MSE / variance, averaged over
  action dimensions). It is the offline half of behaviour cloning: a feature set whose
  probe cannot predict the expert's action will not clone it.
- **objects**: ridge regression feature -> the image-plane centroid (row, col) of each
  ground-truth object, on the frames where the object is visible (at least 20 pixels),
  as the held-out mean error in pixels, next to the error of always predicting the
  training mean (what a feature set that knows nothing scores). Needs a store with
  ``ground_truth/masks``; the gripper is one of the objects of every built-in dataset.

- **binding**: for ``soft``/``soft_geom``, how consistently each ground-truth object
  lands in the same bound slot. Per frame, the object is held by the bound slot whose
  patch mask overlaps it best (IoU > 0.1); the table gives the share of frames of its
  most common slot and of frames where no slot holds it. A policy can only use slot b
  as "the red cup" if the red cup is nearly always in slot b.

``state`` (the proprioceptive state alone) is a row of its own: the blind baseline.
Ridge's penalty is chosen per fold by efficient leave-one-out (scikit-learn's
`RidgeCV`) on standardised inputs (constant dimensions are left at scale 1, so they
cannot blow up). Outputs: a table, and ``probe.csv`` under ``data/eval/<dataset>/``.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.core.errors import ConfigError
from pipeline.engine.tables import aligned
from pipeline.eval.common import dataset_gt_names, up_to_date_store

if TYPE_CHECKING:
    from pipeline.consumers.loader import FeatureStore

DEFAULT_SETS = ("soft", "soft_geom", "flat_cls", "flat_pool")
STATE_ONLY = "state"
MIN_PIXELS = 20  # an object smaller than this in a frame has no centroid worth probing
FILLED_ALWAYS = 0.98  # a bound slot filled in more frames than this carries no presence signal
ALPHAS = np.logspace(-2, 4, 7)
EVAL_DIR = Path("data/eval")


@dataclass
class ProbeRow:
    feature_set: str
    dims: int
    action_r2: float
    action_state_r2: float
    object_error_px: dict[int, float] = field(default_factory=dict)
    object_baseline_px: dict[int, float] = field(default_factory=dict)


@dataclass
class ProbeReport:
    dataset: str
    store: Path
    n_episodes: int
    n_folds: int
    rows: list[ProbeRow]
    gt_names: dict[int, str]
    seconds: float
    binding: dict[int, tuple[int, float, float]] = field(default_factory=dict)  # id -> (slot, share, missing)
    presence: tuple[float, ...] = ()  # per bound slot: share of frames it is filled (bind/present)

    def table(self) -> str:
        ids = sorted({i for r in self.rows for i in r.object_error_px})
        head = ["feature set", "dims", "action R²", "action R² +state"]
        head += [f"{self.gt_names.get(i, f'id {i}')} px" for i in ids]
        rows = [head]
        for r in self.rows:
            cells = [r.feature_set, str(r.dims), f"{r.action_r2:.3f}", f"{r.action_state_r2:.3f}"]
            cells += [f"{r.object_error_px[i]:.1f}" if i in r.object_error_px else "-" for i in ids]
            rows.append(cells)
        if ids:
            base = next((r for r in self.rows if r.object_baseline_px), None)
            if base is not None:
                rows.append(
                    ["(predict the mean)", "", "", "", *(f"{base.object_baseline_px[i]:.1f}" for i in ids)]
                )
        lines = [
            f"Linear probes, {self.dataset}: {self.n_episodes} episodes, {self.n_folds}-fold by episode "
            "(held-out R², higher is better; object centroid error in pixels, lower is better)",
            *aligned(rows),
        ]
        if self.binding:
            lines.append(
                "Binding (soft, soft_geom): share of frames in which each object is in its most common slot"
            )
            brows = [("object", "most common slot", "share of frames", "in no slot")]
            for i, (slot, share, missing) in sorted(self.binding.items()):
                name = self.gt_names.get(i, f"id {i}")
                brows.append(
                    (name, str(slot) if slot >= 0 else "-", f"{100 * share:.0f}%", f"{100 * missing:.0f}%")
                )
            lines += aligned(brows)
        if self.presence:
            lo, hi = min(self.presence), max(self.presence)
            line = f"bound slots: k* = {len(self.presence)}, each filled in {100 * lo:.0f}-{100 * hi:.0f}% of frames"
            if lo > FILLED_ALWAYS:
                line += "; every slot is filled in nearly every frame, so the presence flags say nothing (docs/slots.md)"
            lines.append(line)
        lines.append(f"wall time {self.seconds:.1f} s")
        return "\n".join(lines)


def object_centroids(masks: np.ndarray) -> dict[int, np.ndarray]:
    """GT id -> (F, 2) centroid (row, col) in pixels of each frame; NaN where the object is (nearly) absent."""
    f, h, w = masks.shape
    rows = np.arange(h, dtype=np.float64)[:, None]
    cols = np.arange(w, dtype=np.float64)[None, :]
    out: dict[int, np.ndarray] = {}
    for i in (int(v) for v in np.unique(masks) if v != 0):
        c = np.full((f, 2), np.nan)
        for t in range(f):
            m = masks[t] == i
            n = m.sum()
            if n >= MIN_PIXELS:
                c[t] = ((rows * m).sum() / n, (cols * m).sum() / n)
        out[i] = c
    return out


NOT_VISIBLE = -2  # object_slots: the object covers fewer than MIN_PIXELS pixels in the frame


def object_slots(
    labels: np.ndarray, assignment: np.ndarray, n_slots: int, masks: np.ndarray, ids: Sequence[int]
) -> np.ndarray:
    """(F, len(ids)) the bound slot holding each GT object per frame: the slot whose segment overlaps
    it best (IoU > 0.1), -1 when none does, NOT_VISIBLE when the object is not in the frame.

    labels (F, gh, gw) cluster labels, assignment (F, k*) describe slot per bound slot (-1 missing),
    masks (F, H, W) GT ids with H, W multiples of gh, gw. Overlap is computed on the patch grid,
    with each patch weighted by the fraction of its pixels that belong to the object.
    """
    from stages.describe import slot_label_ids

    f, gh, gw = labels.shape
    _, h, w = masks.shape
    out = np.full((f, len(ids)), -1, dtype=np.int64)
    for t in range(f):
        frac = [(masks[t] == i).reshape(gh, h // gh, gw, w // gw).mean(axis=(1, 3)) for i in ids]
        slot_ids = slot_label_ids(labels[t], n_slots)
        best = np.zeros(len(ids))
        for b, a in enumerate(assignment[t]):
            if a < 0 or a >= len(slot_ids):
                continue
            m = labels[t] == slot_ids[a]
            for j in range(len(ids)):
                inter = float(frac[j][m].sum())
                iou = inter / max(1e-9, m.sum() + frac[j].sum() - inter)
                if iou > 0.1 and iou > best[j]:
                    out[t, j], best[j] = b, iou
        for j, i in enumerate(ids):
            if (masks[t] == i).sum() < MIN_PIXELS:
                out[t, j] = NOT_VISIBLE
    return out


def binding_consistency(
    labels: np.ndarray, assignment: np.ndarray, n_slots: int, masks: np.ndarray, ids: Sequence[int]
) -> dict[int, tuple[int, float, float]]:
    """GT id -> (most common bound slot, its share of frames, share of frames in no slot), over the
    frames where the object is visible (`object_slots`' arguments)."""
    slots = object_slots(labels, assignment, n_slots, masks, ids)
    out = {}
    for j, i in enumerate(ids):
        seen = slots[:, j][slots[:, j] != NOT_VISIBLE]
        held = seen[seen >= 0]
        if held.size:
            values, first, counts = np.unique(held, return_index=True, return_counts=True)
            tied = np.flatnonzero(counts == counts.max())
            slot = int(values[tied[np.argmin(first[tied])]])  # ties: the slot seen first, as before
            share = float(counts.max() / max(1, seen.size))
        else:
            slot, share = -1, 0.0
        out[i] = (slot, share, float((seen == -1).sum() / max(1, seen.size)))
    return out


def _folds(groups: np.ndarray, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from sklearn.model_selection import GroupKFold

    return list(GroupKFold(n_splits=k).split(np.zeros(groups.size), groups=groups))


def _ridge_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray) -> np.ndarray:
    from sklearn.linear_model import RidgeCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    model = make_pipeline(StandardScaler(), RidgeCV(alphas=ALPHAS))
    return model.fit(x_train, y_train).predict(x_test)


def held_out_r2(x: np.ndarray, y: np.ndarray, folds) -> float:
    """Pooled held-out R² over folds, averaged over target dimensions (constant dimensions skipped)."""
    pred = np.zeros_like(y, dtype=np.float64)
    for train, test in folds:
        pred[test] = _ridge_predict(x[train], y[train], x[test])
    var = y.var(axis=0)
    ok = var > 1e-12
    if not ok.any():
        return float("nan")
    return float(np.mean(1.0 - ((pred - y) ** 2).mean(axis=0)[ok] / var[ok]))


def held_out_error(x: np.ndarray, y: np.ndarray, folds) -> tuple[float, float]:
    """Mean Euclidean error of the held-out ridge prediction, and of predicting the training mean."""
    err, base = [], []
    for train, test in folds:
        if train.size < 2 or test.size == 0:
            continue
        pred = _ridge_predict(x[train], y[train], x[test])
        err.append(np.linalg.norm(pred - y[test], axis=1))
        base.append(np.linalg.norm(y[train].mean(axis=0) - y[test], axis=1))
    if not err:
        return float("nan"), float("nan")
    return float(np.concatenate(err).mean()), float(np.concatenate(base).mean())


def probe_store(
    store_path: Path | str, feature_sets: Sequence[str] = DEFAULT_SETS, folds: int = 5
) -> tuple[int, int, list[ProbeRow]]:
    """Probe every feature set of a finished store; (episodes, folds, rows)."""
    from pipeline.consumers.loader import FeatureStore

    fs = FeatureStore(store_path)
    if not fs.has_state():
        raise ConfigError(f"{fs.path}: the store has no frames/state; the probes need proprioception")
    # each feature set's episodes are read once; the first also gives actions and states
    per_set = {name: fs.episodes(name, state=(i == 0)) for i, name in enumerate(feature_sets)}
    base = next(iter(per_set.values())) if per_set else fs.episodes("flat_cls", state=True)
    n_eps = len(base)
    if n_eps < 2:
        raise ConfigError(
            f"{fs.path}: {n_eps} episode(s); probes hold out whole episodes and need at least 2"
        )
    k = min(folds, n_eps)
    groups = np.concatenate([np.full(len(e.action), e.index) for e in base])
    action = np.concatenate([e.action for e in base]).astype(np.float64)
    state = np.concatenate([e.state for e in base]).astype(np.float64)
    frames = np.concatenate([e.start + np.arange(len(e.action)) for e in base])
    split = _folds(groups, k)
    centroids = (
        object_centroids(np.asarray(fs.array("ground_truth/masks"))[frames])
        if "ground_truth/masks" in fs.present_arrays()
        else {}
    )

    def row(name: str, x: np.ndarray) -> ProbeRow:
        r = ProbeRow(name, x.shape[1], held_out_r2(x, action, split), float("nan"))
        r.action_state_r2 = (
            r.action_r2 if name == STATE_ONLY else held_out_r2(np.concatenate([x, state], 1), action, split)
        )
        for i, c in centroids.items():
            seen = np.isfinite(c[:, 0])
            if seen.sum() < 2 * k:
                continue
            sub = _folds(groups[seen], min(k, len(np.unique(groups[seen]))))
            r.object_error_px[i], r.object_baseline_px[i] = held_out_error(x[seen], c[seen], sub)
        return r

    rows = [row(STATE_ONLY, state)]
    for name, eps in per_set.items():
        x = np.concatenate([e.features.reshape(len(e.features), -1) for e in eps]).astype(np.float64)
        rows.append(row(name, x))
    return n_eps, k, rows


def slot_presence(fs: FeatureStore) -> tuple[float, ...]:
    """Per bound slot, the share of frames it is filled (``bind/present``); () without bind. With
    fewer slots than the frames' segments every slot is always filled (docs/slots.md, k*)."""
    if "bind/present" not in fs.present_arrays():
        return ()
    return tuple(float(v) for v in np.asarray(fs.array("bind/present"), bool).mean(axis=0))


def store_binding(fs: FeatureStore, gt_names: dict[int, str]) -> dict[int, tuple[int, float, float]]:
    """`binding_consistency` of a store's bind stage against its ground truth ({} without either)."""
    need = ("cluster/labels", "bind/assignment", "describe/valid", "ground_truth/masks")
    if not gt_names or not all(n in fs.present_arrays() for n in need):
        return {}
    arrays = {n: np.asarray(fs.array(n)) for n in need}
    (gh, gw), (h, w) = arrays["cluster/labels"].shape[1:], arrays["ground_truth/masks"].shape[1:]
    if h % gh or w % gw:  # a patch grid that does not tile the frame: no per-patch overlap
        return {}
    return binding_consistency(
        arrays["cluster/labels"],
        arrays["bind/assignment"],
        arrays["describe/valid"].shape[1],
        arrays["ground_truth/masks"],
        sorted(gt_names),
    )


def eval_probe(
    dataset: str,
    *,
    store: Path | None = None,
    feature_sets: Sequence[str] = DEFAULT_SETS,
    folds: int = 5,
    overrides: Sequence[str] = (),
    out_dir: Path | None = None,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> ProbeReport:
    """Bring `dataset`'s store up to date, probe its feature sets, print the table, write probe.csv."""
    from pipeline.engine.config import build_config
    from pipeline.engine.registry import all_stages

    t0 = time.perf_counter()
    config = build_config(dataset, list(all_stages()), list(overrides))
    store = up_to_date_store(config, store, progress=progress, echo=echo)
    n_eps, k, rows = probe_store(store, feature_sets, folds)
    gt_names = dataset_gt_names(config)
    from pipeline.consumers.loader import FeatureStore

    fs = FeatureStore(store)  # one open for the binding table and the slot presence
    report = ProbeReport(
        dataset, store, n_eps, k, rows, gt_names, 0.0, store_binding(fs, gt_names), slot_presence(fs)
    )
    report.seconds = time.perf_counter() - t0
    out = out_dir or EVAL_DIR / dataset
    out.mkdir(parents=True, exist_ok=True)
    with (out / "probe.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["dataset", "feature_set", "dims", "target", "metric", "value", "mean_baseline"])
        for r in rows:
            w.writerow([dataset, r.feature_set, r.dims, "action", "r2", f"{r.action_r2:.4f}", ""])
            w.writerow([dataset, r.feature_set, r.dims, "action+state", "r2", f"{r.action_state_r2:.4f}", ""])
            for i, e in r.object_error_px.items():
                name = report.gt_names.get(i, f"id {i}")
                w.writerow(
                    [
                        dataset,
                        r.feature_set,
                        r.dims,
                        f"{name} centroid",
                        "px",
                        f"{e:.2f}",
                        f"{r.object_baseline_px[i]:.2f}",
                    ]
                )
    echo(report.table())
    echo(f"wrote {out / 'probe.csv'}")
    return report
