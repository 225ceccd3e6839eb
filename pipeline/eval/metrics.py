"""Segmentation metrics of the paper's Table I, on integer label maps.

- ARI (adjusted Rand index, scikit-learn's `adjusted_rand_score`) over all pixels
  (`ari`) and over ground-truth foreground pixels only (`fg_ari`, the object-centric
  literature's FG-ARI: whatever a method does with the background does not count).
- Segmentation covering (Arbeláez et al. 2010; Engelcke et al. 2019): each
  ground-truth segment is matched to the predicted segment of highest IoU. The
  paper's appendix defines MSC as the *unweighted* mean of those IoUs (Genesis'
  "mSC"); `weighted=True` gives the size-weighted "SC" instead. `msc` covers every
  ground-truth segment, background included. `fg_msc` is Genesis'
  ``average_segcover(..., ignore_background=True)``: only ground-truth objects
  (label > 0) are segments to cover, and each is compared with the *whole*
  predicted segment, background pixels included, so a segment that spills onto
  the background is penalised (dropping those pixels first would forgive it).

The paper's Table I "ARI" is the foreground ARI and its "MSC" the foreground
covering of the object-centric literature it compares with (Genesis-v2, AST-SEG
on Shapestacks): `fg_ari` and `fg_msc` here.

Over-segmentation and time (VideoSAUR, SlotContrast and SlotCurri report these for video
object discovery):

- `fragmentation`: predicted segments per ground-truth object. Each predicted segment
  (label > 0) belongs to the ground-truth region holding most of its pixels; the score
  is the mean count over the objects that own at least one segment (1 = one segment
  each; an arm cut in three counts 3; an object merged into another owns none and is
  left to FG-ARI).
- `temporal_consistency`: over consecutive frame pairs of an episode and the objects in
  both, the fraction in which the object's dominant predicted id (the label covering
  most of it) is the same, and not background, in both frames.
- `video_fg_ari`: FG-ARI over all foreground pixels of an episode at once, so a label
  must mean the same object in every frame to score (labels that swap between frames
  score as if the object were split).

All per-frame functions take one frame; `frame_scores` computes every variant at once and
upsamples patch-level predictions to the ground truth's resolution. Each metric
is in [0, 1] (ARI can go below 0 for worse-than-chance); NaN where undefined (no
foreground pixels).
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import adjusted_rand_score
from sklearn.metrics.cluster import contingency_matrix


def upsample_labels(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour upsampling of label maps (..., gh, gw) to (..., H, W).

    Pixel (y, x) takes the label of the patch containing its centre, so a grid
    that does not divide the image evenly is still covered without gaps.
    """
    gh, gw = labels.shape[-2:]
    h, w = shape
    rows = np.minimum(((np.arange(h) + 0.5) * gh / h).astype(np.int64), gh - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * gw / w).astype(np.int64), gw - 1)
    return labels[..., rows[:, None], cols[None, :]]


def _pair(gt: np.ndarray, pred: np.ndarray, foreground: bool) -> tuple[np.ndarray, np.ndarray]:
    if gt.shape != pred.shape:
        raise ValueError(f"ground truth {gt.shape} and prediction {pred.shape} differ in shape")
    g, p = gt.reshape(-1), pred.reshape(-1)
    if foreground:
        fg = g != 0
        g, p = g[fg], p[fg]
    return g, p


def ari(gt: np.ndarray, pred: np.ndarray, foreground: bool = False) -> float:
    """Adjusted Rand index of two label maps; `foreground` ignores ground-truth background (0)."""
    g, p = _pair(gt, pred, foreground)
    if g.size == 0:
        return float("nan")
    return float(adjusted_rand_score(g, p))


def _best_ious(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(GT ids, each GT segment's best IoU with a whole predicted segment, GT segment sizes)."""
    g, p = _pair(gt, pred, foreground=False)
    c = contingency_matrix(g, p).astype(np.float64)  # (GT segments, predicted segments)
    gt_size, pred_size = c.sum(axis=1), c.sum(axis=0)
    return np.unique(g), (c / (gt_size[:, None] + pred_size[None, :] - c)).max(axis=1), gt_size


def covering(gt: np.ndarray, pred: np.ndarray, foreground: bool = False, weighted: bool = False) -> float:
    """Segmentation covering of `gt` by `pred`: mean over GT segments of the best IoU.

    Unweighted (MSC, the paper's metric) by default; `weighted` weights each GT
    segment by its pixel count (SC). `foreground`: background (GT 0) is not a
    segment to cover, but predicted segments keep all their pixels (Genesis).
    """
    gt_ids, best, gt_size = _best_ious(gt, pred)
    if foreground:
        fg = gt_ids != 0
        best, gt_size = best[fg], gt_size[fg]
    if best.size == 0:
        return float("nan")
    if weighted:
        return float((best * gt_size).sum() / gt_size.sum())
    return float(best.mean())


def object_ious(gt: np.ndarray, pred: np.ndarray) -> dict[int, float]:
    """Best IoU of each ground-truth object (id > 0) with a whole predicted segment:
    the per-object terms of FG-MSC, to see which objects a method finds."""
    gt_ids, best, _ = _best_ious(gt, pred)
    return {int(i): float(b) for i, b in zip(gt_ids, best) if i != 0}


def dominant_ids(gt: np.ndarray, pred: np.ndarray) -> dict[int, int]:
    """Ground-truth object id -> the predicted label covering most of its pixels (0 included)."""
    g, p = _pair(gt, pred, foreground=True)
    out = {}
    for i in np.unique(g):
        labels, counts = np.unique(p[g == i], return_counts=True)
        out[int(i)] = int(labels[np.argmax(counts)])
    return out


def fragmentation(gt: np.ndarray, pred: np.ndarray) -> float:
    """Mean number of predicted segments per ground-truth object that owns any (module doc)."""
    g, p = _pair(gt, pred, foreground=False)
    c = contingency_matrix(g, p)  # (GT regions, predicted labels), sorted ids
    gt_ids, pred_ids = np.unique(g), np.unique(p)
    owner = gt_ids[np.argmax(c, axis=0)]  # the GT region holding most of each predicted segment
    owner = owner[pred_ids != 0]
    counts = np.bincount(np.searchsorted(gt_ids, owner[owner != 0]), minlength=gt_ids.size)
    owned = counts[counts > 0]
    return float(owned.mean()) if owned.size else float("nan")


def temporal_consistency(gts: np.ndarray, preds: np.ndarray) -> tuple[int, int]:
    """(pairs kept, pairs) over consecutive frames (T, H, W) of one episode and the objects in both."""
    if len(gts) != len(preds):
        raise ValueError(f"{len(gts)} ground-truth frames but {len(preds)} predictions")
    kept = pairs = 0
    prev = None
    for g, p in zip(gts, preds, strict=True):
        now = dominant_ids(g, p)
        if prev is not None:
            for obj in now.keys() & prev.keys():
                pairs += 1
                kept += int(now[obj] == prev[obj] != 0)
        prev = now
    return kept, pairs


def video_fg_ari(gts: np.ndarray, preds: np.ndarray) -> float:
    """FG-ARI over every foreground pixel of an episode's frames (T, H, W) at once."""
    return ari(np.asarray(gts), np.asarray(preds), foreground=True)


def msc(gt: np.ndarray, pred: np.ndarray, foreground: bool = False) -> float:
    """Mean segmentation covering (unweighted), as in the paper's appendix."""
    return covering(gt, pred, foreground=foreground, weighted=False)


def frame_scores(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """All metric variants for one frame; `pred` may be patch labels (gh, gw), upsampled to gt's size."""
    if pred.shape != gt.shape:
        if pred.ndim != 2 or gt.ndim != 2:
            raise ValueError(f"need 2-D label maps, got ground truth {gt.shape} and prediction {pred.shape}")
        pred = upsample_labels(pred, gt.shape)
    return {
        "ari": ari(gt, pred),
        "fg_ari": ari(gt, pred, foreground=True),
        "msc": covering(gt, pred),
        "fg_msc": covering(gt, pred, foreground=True),
        "sc": covering(gt, pred, weighted=True),
        "fragmentation": fragmentation(gt, pred),
    }


def mean_scores(gts: np.ndarray, preds: np.ndarray) -> dict[str, float]:
    """Per-metric mean over frames (F, H, W) vs (F, H, W) or (F, gh, gw); NaN frames are skipped."""
    if len(gts) != len(preds):
        raise ValueError(f"{len(gts)} ground-truth frames but {len(preds)} predictions")
    rows = [frame_scores(g, p) for g, p in zip(gts, preds, strict=True)]
    if not rows:
        raise ValueError("no frames to score")
    keys = rows[0].keys()
    out = {}
    for k in keys:
        vals = np.array([r[k] for r in rows])
        out[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
    return out
