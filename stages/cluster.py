"""`cluster`: individuate objects by spectral clustering of the symmetrised rollout (paper 3.2).

Per frame, over the patches `background` kept (all patches when that stage is off):

    A_s = minmax(R + Rᵀ) + weight · minmax(S),  S_ij = exp(-|p_i - p_j|² / (2 bandwidth²))

with R the attention rollout and p the patch grid positions divided by the longer
grid side (so `bandwidth` is a fraction of the image, independent of patch size).
The diagonal is zeroed before scaling: rollout's (A + I) products put most mass on
self-attention, which would otherwise set the max and squash every real edge.
The number of clusters comes from the eigengap of the normalised Laplacian within
[k_min, k_max]; k-means (seeded) on the row-normalised embedding assigns patches.
Clusters smaller than `min_area` (fraction of all patches) are merged into the
cluster they are most affine to, or dropped to background. Labels are 1..n in
order of decreasing area; 0 is background.

Backbones without attention (ConvNeXt, the paper's SOFT*) have no rollout: R is
then the cosine similarity of the patch features (negative values clipped to 0),
as the paper clusters the last convolutional features for them. The same holds
when attend ran with `rollout_dtype=none`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.config import ConfigError
from pipeline.stage import Arrays, Stage, param
from stages.spectral import minmax, spectral_clusters


@dataclass(frozen=True)
class Params:
    k_min: int = param(1, help="fewest clusters the eigengap may choose")
    k_max: int = param(8, help="most clusters the eigengap may choose (<= 127, labels are int8)")
    bandwidth: float = param(
        0.2, help="Gaussian bandwidth of the position similarity S, fraction of grid side"
    )
    weight: float = param(1.0, help="weight w of minmax(S) in the affinity")
    min_area: float = param(0.005, help="clusters below this fraction of all patches are merged or dropped")
    small: Literal["merge", "drop"] = param("merge", help="what happens to clusters below min_area")
    seed: int = param(0, help="k-means seed")
    n_init: int = param(4, help="k-means restarts")

    def __post_init__(self) -> None:
        if self.k_min < 1:
            raise ConfigError(f"cluster.k_min must be >= 1, got {self.k_min}")
        if self.k_min > self.k_max:
            raise ConfigError(f"cluster.k_min ({self.k_min}) > cluster.k_max ({self.k_max})")
        if self.k_max > 127:
            raise ConfigError(f"cluster.k_max must be <= 127 (labels are int8), got {self.k_max}")
        if self.bandwidth <= 0:
            raise ConfigError(f"cluster.bandwidth must be > 0, got {self.bandwidth}")
        if self.weight < 0:
            raise ConfigError(f"cluster.weight must be >= 0, got {self.weight}")
        if not 0 <= self.min_area < 1:
            raise ConfigError(f"cluster.min_area must be in [0, 1), got {self.min_area}")
        if self.small not in ("merge", "drop"):
            raise ConfigError(f"cluster.small must be 'merge' or 'drop', got {self.small!r}")


@functools.lru_cache(maxsize=16)
def position_similarity(gh: int, gw: int, bandwidth: float) -> np.ndarray:
    """(N, N) Gaussian similarity of patch grid positions, positions scaled by the longer side."""
    r, c = np.divmod(np.arange(gh * gw), gw)
    pos = np.stack([r, c], axis=1).astype(np.float64) / max(gh, gw)
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    s = np.exp(-d2 / (2.0 * bandwidth**2))
    s.setflags(write=False)
    return s


def affinity(rollout: np.ndarray, idx: np.ndarray, gh: int, gw: int, p: Params) -> np.ndarray:
    """A_s over the patches `idx` (float64, zero diagonal)."""
    r = rollout[np.ix_(idx, idx)].astype(np.float64)
    sym = r + r.T
    off = ~np.eye(idx.size, dtype=bool)
    a = minmax(sym, off)
    if p.weight > 0:
        s = position_similarity(gh, gw, p.bandwidth)[np.ix_(idx, idx)]
        a = a + p.weight * minmax(s, off)
    np.fill_diagonal(a, 0.0)
    return a


def _resolve_small(labels: np.ndarray, k: int, a: np.ndarray, n_total: int, p: Params) -> np.ndarray:
    """Merge or drop clusters below min_area; returns labels in -1 (dropped) or 0..k-1."""
    sizes = np.bincount(labels, minlength=k)
    small = sizes < p.min_area * n_total
    if not small.any():
        return labels
    out = labels.copy()
    big = np.flatnonzero(~small)
    if p.small == "drop" or big.size == 0:
        out[small[labels]] = -1
        return out
    for c in np.flatnonzero(small):
        members = np.flatnonzero(labels == c)
        # Total affinity of this cluster's patches to each big cluster; the best one absorbs it.
        to_big = np.array([a[np.ix_(members, np.flatnonzero(labels == b))].sum() for b in big])
        out[members] = big[int(np.argmax(to_big))]
    return out


def _relabel(labels: np.ndarray) -> np.ndarray:
    """Map cluster ids (>= 0; -1 = dropped) to 1..n by decreasing size (ties: first patch); -1 -> 0."""
    out = np.zeros(labels.shape, dtype=np.int64)
    ids = [c for c in np.unique(labels) if c >= 0]
    order = sorted(ids, key=lambda c: (-int((labels == c).sum()), int(np.argmax(labels == c))))
    for new, c in enumerate(order, start=1):
        out[labels == c] = new
    return out


def cluster_frame(rollout: np.ndarray, keep: np.ndarray, gh: int, gw: int, p: Params) -> np.ndarray:
    """Patch labels (N,) in 0..n for one frame; `rollout` (N, N), `keep` (N,) bool."""
    n_total = gh * gw
    idx = np.flatnonzero(keep)
    out = np.zeros(n_total, dtype=np.int64)
    if idx.size == 0:
        return out
    a = affinity(rollout, idx, gh, gw, p)
    labels, k = spectral_clusters(a, p.k_min, p.k_max, seed=p.seed, n_init=p.n_init)
    labels = _resolve_small(labels, k, a, n_total, p)
    out[idx] = _relabel(labels)
    return out


def feature_similarity(feats: np.ndarray) -> np.ndarray:
    """(F, N, N) clipped cosine similarity of patch features: the affinity when there is no rollout."""
    f = np.asarray(feats, dtype=np.float32)
    f = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-6)
    return np.clip(f @ f.transpose(0, 2, 1), 0.0, None)


def compute(p: Params, inputs: Arrays, state: Arrays) -> dict[str, np.ndarray]:
    rollout = (
        inputs["attend/rollout"] if "attend/rollout" in inputs else feature_similarity(inputs["attend/feats"])
    )
    grid = np.asarray(inputs["attend/grid_shape"])
    episodes = np.asarray(inputs["frames/episode_index"])
    frames = np.asarray(inputs["frames/frame_index"])
    keep_all = inputs.get("background/keep")
    n_frames, n = rollout.shape[:2]
    gh, gw = (int(v) for v in grid.max(axis=0)) if n_frames else (0, 0)
    labels = np.zeros((n_frames, gh, gw), dtype=np.int8)
    n_objects = np.zeros(n_frames, dtype=np.int16)
    for i in range(n_frames):
        where = f"episode {int(episodes[i])} frame {int(frames[i])}"
        fh, fw = int(grid[i, 0]), int(grid[i, 1])
        if fh * fw != n or rollout.shape[2] != n:
            raise ValueError(
                f"cluster: {where}: attend/rollout is {rollout.shape[1:]} but attend/grid_shape is ({fh}, {fw})"
            )
        r = np.asarray(rollout[i], dtype=np.float32)
        if not np.isfinite(r).all():
            bad = int((~np.isfinite(r)).sum())
            raise ValueError(f"cluster: {where}: attend/rollout has {bad} non-finite (NaN/inf) values")
        keep = np.ones(n, dtype=bool) if keep_all is None else np.asarray(keep_all[i], dtype=bool)
        lab = cluster_frame(r, keep, fh, fw, p)
        labels[i, :fh, :fw] = lab.reshape(fh, fw)
        n_objects[i] = int(lab.max())
    return {"cluster/labels": labels, "cluster/n_objects": n_objects}


STAGE = Stage(
    name="cluster",
    params=Params,
    reads=("attend/grid_shape", "attend/feats", "frames/episode_index", "frames/frame_index"),
    optional_reads=("attend/rollout", "background/keep"),
    writes=("cluster/labels", "cluster/n_objects"),
    compute=compute,
    version="1",
    doc="Spectral clustering of minmax(R+Rᵀ) + w·minmax(S) over kept patches, k by eigengap.",
)
