"""`cluster`: individuate objects by spectral clustering of the attention rollout (paper 3.2).

Per frame, over the patches `background` kept (all patches when that stage is off):

    A = minmax(P) + weight · minmax(S),  S_ij = exp(-|p_i - p_j|² / (2 bandwidth²))

with R the attention rollout, P its symmetric similarity, and p the patch grid positions
divided by the longer grid side (`bandwidth` is a fraction of the image). Two choices of P:

- ``affinity="profile"`` (default): the cosine similarity of rollout rows, P_ij =
  cos(R_i, R_j). Row i of R says which input patches patch i's final token draws
  from; two patches of one object draw from the same inputs, whereas the raw entry
  R_ij is large only for close neighbours. Measured on the tuning scenes (`docs/discovery.md`),
  it separates objects better than the paper's sum at equal k.
- ``affinity="sum"``: the paper's P = R + Rᵀ (diagonal zeroed before scaling, since
  rollout's (A + I) products put most mass on self-attention).

The position term S defaults to weight 0: minmax(S) is dense and its mean is 2-4x that
of the rollout term over the kept patches, so at the paper's plain sum (weight 1) it
dominates and splits large objects (the arm) into position-compact pieces; on the
tuning scenes every weight > 0 lowered FG-ARI once k was chosen well.

k rule (`stages.spectral.choose_k`, shared with the ODIN baseline): each patch keeps its
`knn_fraction`·n strongest edges (at least 5, symmetrised) and k is the largest eigengap
of that graph's normalised Laplacian within [k_min, k_max]. On a dense graph the first
gap dominates and k = 1 wins almost always; the sparse graph keeps weak links between
objects and restores the gap at the true k. The rule assumes each object holds at least
about `knn_fraction` of the kept patches (smaller ones get edges to their neighbours and
may merge with them): 0.2 measured best on the tuning scenes, where the arm and the nail
box are large and 0.1-0.15 split them (docs/discovery.md). `k_min=2`: a manipulation frame always holds
the effector and something else, and k = 1 would make every slot the whole scene. The
leading eigenvalues are stored per frame (`cluster/eigvals`) so a user can see why k was
chosen. k-means (seeded) on the row-normalised embedding assigns patches.
Clusters smaller than `min_area` (fraction of all patches) are merged into the
cluster they are most affine to, or dropped to background. Labels are 1..n in
order of decreasing area; 0 is background.

With `motion_cut` < 1 (default 1: off), A is multiplied by 1 - (1 - motion_cut)·|m_i - m_j|,
m the fraction of each patch that differs from its episode's still picture (stage motion): it
only separates a moving patch from a still one (a cup in the gripper's jaws from the gripper)
and never joins what the rollout keeps apart. It lifts pickupcup and splits robosuite's arm
between its still base and moving links (docs/discovery.md, "Motion"), and a store built with
it cannot feed rollouts, so it stays off; with `motion.enabled=true`, `track` uses the cue.
At 1 cluster does not read the cue at all (`uses_optional`): enabling motion leaves cluster,
and what is built on it, fresh.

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
import scipy.ndimage
import scipy.sparse.csgraph
import torch

from pipeline.core.errors import ConfigError
from pipeline.core.stage import Arrays, Stage, param
from pipeline.models.devices import backend_param, check_backend, device_param, tensor_device
from stages.spectral import choose_k, eigengap_k, embed_rows, kmeans_labels, minmax, spectra_torch


@dataclass(frozen=True)
class Params:
    affinity: Literal["profile", "sum"] = param(
        "profile", help="profile: cosine of rollout rows; sum: the paper's R + Rᵀ"
    )
    k_min: int = param(2, help="fewest clusters the eigengap may choose")
    knn_fraction: float = param(
        0.2, help="each patch keeps this fraction of the kept patches as neighbours (>= 5); 0 = dense graph"
    )
    k_max: int = param(8, help="most clusters the eigengap may choose (<= 127, labels are int8)")
    bandwidth: float = param(
        0.2, help="Gaussian bandwidth of the position similarity S, fraction of grid side"
    )
    weight: float = param(0.0, help="weight w of minmax(S) in the affinity (the paper's plain sum: 1)")
    min_area: float = param(0.005, help="clusters below this fraction of all patches are merged or dropped")
    small: Literal["merge", "drop"] = param("merge", help="what happens to clusters below min_area")
    split_gap: int = param(
        2,
        help="a cluster whose pieces lie more than this many patches apart becomes one cluster per "
        "piece (each at least min_area); 0 = never split",
    )
    motion_cut: float = param(
        1.0,
        help="affinity of a moving and a still patch is scaled towards this (stage motion's cue); "
        "1 = ignore motion (the default; a store built with < 1 cannot feed eval-bc's rollouts)",
    )
    seed: int = param(0, help="k-means seed")
    n_init: int = param(4, help="k-means restarts")
    backend: Literal["auto", "numpy", "torch"] = backend_param(
        "numpy", "affinity, kNN graph and eigh batched"
    )
    device: str = device_param()

    def __post_init__(self) -> None:
        if self.k_min < 1:
            raise ConfigError(f"cluster.k_min must be >= 1, got {self.k_min}")
        if self.k_min > self.k_max:
            raise ConfigError(f"cluster.k_min ({self.k_min}) > cluster.k_max ({self.k_max})")
        if self.k_max > 127:
            raise ConfigError(f"cluster.k_max must be <= 127 (labels are int8), got {self.k_max}")
        if not 0 <= self.knn_fraction < 1:
            raise ConfigError(
                f"cluster.knn_fraction must be in [0, 1) (0 = dense graph), got {self.knn_fraction}"
            )
        if self.affinity not in ("profile", "sum"):
            raise ConfigError(f"cluster.affinity must be 'profile' or 'sum', got {self.affinity!r}")
        if self.bandwidth <= 0:
            raise ConfigError(f"cluster.bandwidth must be > 0, got {self.bandwidth}")
        if self.weight < 0:
            raise ConfigError(f"cluster.weight must be >= 0, got {self.weight}")
        if not 0 <= self.min_area < 1:
            raise ConfigError(f"cluster.min_area must be in [0, 1), got {self.min_area}")
        if self.split_gap < 0:
            raise ConfigError(f"cluster.split_gap must be >= 0 (0 = never split), got {self.split_gap}")
        if not 0 <= self.motion_cut <= 1:
            raise ConfigError(
                f"cluster.motion_cut must be in [0, 1] (1 = ignore motion), got {self.motion_cut}"
            )
        if self.small not in ("merge", "drop"):
            raise ConfigError(f"cluster.small must be 'merge' or 'drop', got {self.small!r}")
        check_backend("cluster", self.backend, "numpy")


@functools.lru_cache(maxsize=16)
def position_similarity(gh: int, gw: int, bandwidth: float) -> np.ndarray:
    """(N, N) Gaussian similarity of patch grid positions, positions scaled by the longer side."""
    r, c = np.divmod(np.arange(gh * gw), gw)
    pos = np.stack([r, c], axis=1).astype(np.float64) / max(gh, gw)
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    s = np.exp(-d2 / (2.0 * bandwidth**2))
    s.setflags(write=False)
    return s


def rollout_similarity(rollout: np.ndarray, idx: np.ndarray, mode: str) -> np.ndarray:
    """P over the patches `idx` (float64): cosine of rollout rows ("profile") or R + Rᵀ ("sum")."""
    if mode == "profile":
        rows = np.asarray(rollout[idx], dtype=np.float64)
        rows = rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
        return rows @ rows.T
    r = rollout[np.ix_(idx, idx)].astype(np.float64)
    return r + r.T


def motion_factor(moving: np.ndarray, cut: float) -> np.ndarray:
    """(..., n, n) 1 - (1 - cut)·|m_i - m_j| for moving fractions m (..., n); 1 where a frame has no cue.

    It only separates: two moving patches, or two still ones, keep the rollout's affinity, so
    the cue never joins what the rollout tells apart (a gripper and its arm both move).
    """
    m = np.asarray(moving, dtype=np.float64)
    factor = 1.0 - (1.0 - cut) * np.abs(m[..., :, None] - m[..., None, :])
    return np.where(np.isnan(factor), 1.0, factor)


def affinity(
    rollout: np.ndarray, idx: np.ndarray, gh: int, gw: int, p: Params, moving: np.ndarray | None = None
) -> np.ndarray:
    """A over the patches `idx` (float64, zero diagonal); `moving` (N,) from stage motion, or None."""
    off = ~np.eye(idx.size, dtype=bool)
    a = minmax(rollout_similarity(rollout, idx, p.affinity), off)
    if p.weight > 0:
        s = position_similarity(gh, gw, p.bandwidth)[np.ix_(idx, idx)]
        a = a + p.weight * minmax(s, off)
    if moving is not None and p.motion_cut < 1:
        a = a * motion_factor(moving[idx], p.motion_cut)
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


SPLIT_FRACTION = 0.5  # a piece splits off only when at least this fraction of the cluster's largest


def split_apart(labels: np.ndarray, gh: int, gw: int, gap: int, min_size: float) -> np.ndarray:
    """Labels (N,) in 0..n over the grid with each cluster's far-apart pieces made clusters of their own.

    Two look-alike objects (two arms, two cups) draw from the same inputs, so the rollout
    gives them one cluster; on the patch grid they are apart. Pieces within `gap` patches
    of each other (Chebyshev distance of their nearest patches; touching = 1) stay one
    object, so a thin occluder (a gripper across a handle) does not cut it. A piece splits off
    only when it is at least half the size of the largest (look-alike instances are of a size)
    and at least `min_size` patches: on the tuning scenes, splitting every piece above min_area
    cut the arm where background removal had left gaps in it (fragmentation 1.00 -> 1.35 on a
    drawer scene). A connected cluster is never split.
    """
    if gap <= 0:
        return labels
    grid = labels.reshape(gh, gw)
    out = labels.copy().reshape(gh, gw)
    next_id = int(labels.max()) + 1
    eight = scipy.ndimage.generate_binary_structure(2, 2)
    for c in range(1, int(labels.max()) + 1):
        pieces, n = scipy.ndimage.label(grid == c, structure=eight)
        if n < 2:
            continue
        # Pieces i and j are one object when j meets i dilated by `gap`: their distance is at most `gap`.
        near = np.zeros((n + 1, n + 1), dtype=bool)
        for i in range(1, n + 1):
            grown = scipy.ndimage.binary_dilation(pieces == i, structure=eight, iterations=gap)
            near[i, np.unique(pieces[grown])] = True
        _, group_of_piece = scipy.sparse.csgraph.connected_components(near[1:, 1:], directed=False)
        group = np.concatenate([[-1], group_of_piece])[pieces]  # (gh, gw), meaningful on the cluster
        ids, sizes = np.unique(group[pieces > 0], return_counts=True)
        if ids.size < 2:
            continue
        for g in ids[np.argsort(-sizes, kind="stable")][1:]:
            # an object of its own is comparable to the piece it leaves: half its size or more
            if sizes[ids == g][0] >= max(min_size, SPLIT_FRACTION * sizes.max()):
                out[(pieces > 0) & (group == g)] = next_id
                next_id += 1
    return out.reshape(-1)


def _relabel(labels: np.ndarray) -> np.ndarray:
    """Map cluster ids (>= 0; -1 = dropped) to 1..n by decreasing size (ties: first patch); -1 -> 0."""
    out = np.zeros(labels.shape, dtype=np.int64)
    ids = [c for c in np.unique(labels) if c >= 0]
    order = sorted(ids, key=lambda c: (-int((labels == c).sum()), int(np.argmax(labels == c))))
    for new, c in enumerate(order, start=1):
        out[labels == c] = new
    return out


def cluster_frame(
    rollout: np.ndarray, keep: np.ndarray, gh: int, gw: int, p: Params, moving: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Patch labels (N,) in 0..n for one frame, and the leading Laplacian eigenvalues
    (k_max + 1, NaN-padded) that chose k; `rollout` (N, N), `keep` (N,) bool, `moving` (N,) or None."""
    n_total = gh * gw
    idx = np.flatnonzero(keep)
    out = np.zeros(n_total, dtype=np.int64)
    eig = np.full(p.k_max + 1, np.nan, dtype=np.float32)
    if idx.size == 0:
        return out, eig
    a = affinity(rollout, idx, gh, gw, p, moving)
    k, vals, vecs = choose_k(a, p.k_min, p.k_max, p.knn_fraction)
    return _assign(a, idx, k, vals, vecs, (gh, gw), p)


def _assign(
    a: np.ndarray,
    idx: np.ndarray,
    k: int,
    vals: np.ndarray,
    vecs: np.ndarray,
    grid: tuple[int, int],
    p: Params,
) -> tuple[np.ndarray, np.ndarray]:
    """k-means on the embedding, small clusters resolved, far-apart pieces split, labels 1..n over
    all patches; eigvals padded."""
    gh, gw = grid
    n_total = gh * gw
    out = np.zeros(n_total, dtype=np.int64)
    eig = np.full(p.k_max + 1, np.nan, dtype=np.float32)
    eig[: vals.size] = vals
    labels = kmeans_labels(embed_rows(vecs, k), k, p.seed, p.n_init)
    labels = _resolve_small(labels, int(labels.max()) + 1, a, n_total, p)
    out[idx] = _relabel(labels)
    if p.split_gap > 0:
        out = _relabel(split_apart(out, gh, gw, p.split_gap, p.min_area * n_total) - 1)
    return out, eig


def cluster_frames_torch(
    rollout: np.ndarray,
    keep: np.ndarray,
    gh: int,
    gw: int,
    p: Params,
    device: torch.device,
    moving: np.ndarray | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`cluster_frame` for F frames (rollout (F, N, N), keep (F, N)) with the affinity, the kNN graph
    and the eigen-decomposition batched on `device`; k-means (n <= N points in <= k_max dimensions)
    stays with scikit-learn, which seeds it the same way on every device."""
    r = torch.from_numpy(np.ascontiguousarray(rollout)).to(device, torch.float64)
    valid = torch.from_numpy(np.ascontiguousarray(keep)).to(device)
    n = r.shape[1]
    eye = torch.eye(n, dtype=torch.bool, device=device)
    off = valid[:, :, None] & valid[:, None, :] & ~eye
    if p.affinity == "profile":
        rows = r / torch.clamp(torch.linalg.vector_norm(r, dim=2, keepdim=True), min=1e-12)
        sim = rows @ rows.transpose(1, 2)
    else:
        sim = r + r.transpose(1, 2)
    a = _minmax_torch(sim, off)
    if p.weight > 0:
        cached = np.array(position_similarity(gh, gw, p.bandwidth))  # a writable copy of the cached array
        s = torch.from_numpy(cached).to(device)
        a = a + p.weight * _minmax_torch(s.expand_as(a), off)
    if moving is not None and p.motion_cut < 1:
        a = a * torch.from_numpy(motion_factor(moving, p.motion_cut)).to(device)
    a = torch.where(off, a, 0.0)
    spectra = spectra_torch(a, valid, p.k_max, p.knn_fraction)
    out = []
    for i, (vals, vecs) in enumerate(spectra):
        idx = np.flatnonzero(keep[i])
        if idx.size == 0:
            out.append((np.zeros(gh * gw, np.int64), np.full(p.k_max + 1, np.nan, np.float32)))
            continue
        k = eigengap_k(vals, p.k_min, p.k_max)
        at = torch.from_numpy(idx).to(device)
        a_i = a[i][at][:, at].cpu().numpy()
        out.append(_assign(a_i, idx, k, vals, vecs, (gh, gw), p))
    return out


def _minmax_torch(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """`minmax` per frame of (F, N, N) over each frame's `mask`; a frame with no spread maps to 0."""
    lo = torch.where(mask, x, torch.inf).amin(dim=(1, 2), keepdim=True)
    hi = torch.where(mask, x, -torch.inf).amax(dim=(1, 2), keepdim=True)
    spread = hi - lo
    ok = torch.isfinite(spread) & (spread > 0)
    return torch.where(ok, (x - lo) / torch.where(ok, spread, 1.0), 0.0)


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
    moving = inputs.get("motion/moving")
    moving = None if moving is None else np.asarray(moving, dtype=np.float32)
    n_frames, n = rollout.shape[:2]
    gh, gw = (int(v) for v in grid.max(axis=0)) if n_frames else (0, 0)
    labels = np.zeros((n_frames, gh, gw), dtype=np.int8)
    n_objects = np.zeros(n_frames, dtype=np.int16)
    eigvals = np.full((n_frames, p.k_max + 1), np.nan, dtype=np.float32)
    for i in range(n_frames):
        where = f"episode {int(episodes[i])} frame {int(frames[i])}"
        fh, fw = int(grid[i, 0]), int(grid[i, 1])
        if fh * fw != n or rollout.shape[2] != n:
            raise ValueError(
                f"cluster: {where}: attend/rollout is {rollout.shape[1:]} but attend/grid_shape is ({fh}, {fw})"
            )
        if not np.isfinite(rollout[i]).all():
            bad = int((~np.isfinite(rollout[i])).sum())
            raise ValueError(f"cluster: {where}: attend/rollout has {bad} non-finite (NaN/inf) values")
    keep = np.ones((n_frames, n), dtype=bool) if keep_all is None else np.asarray(keep_all, dtype=bool)
    device = tensor_device(p.backend, p.device)
    one_grid = bool(n_frames) and bool((grid == grid[0]).all())
    if device is not None and one_grid:
        with torch.inference_mode():
            results = cluster_frames_torch(np.asarray(rollout), keep, gh, gw, p, device, moving)
    else:
        results = [
            cluster_frame(
                np.asarray(rollout[i], dtype=np.float32),
                keep[i],
                int(grid[i, 0]),
                int(grid[i, 1]),
                p,
                None if moving is None else moving[i],
            )
            for i in range(n_frames)
        ]
    for i, (lab, eig) in enumerate(results):
        fh, fw = int(grid[i, 0]), int(grid[i, 1])
        eigvals[i] = eig
        labels[i, :fh, :fw] = lab.reshape(fh, fw)
        n_objects[i] = int(lab.max())
    return {"cluster/labels": labels, "cluster/n_objects": n_objects, "cluster/eigvals": eigvals}


def uses_optional(p: Params) -> tuple[str, ...]:
    """motion's cue only with a cut: at `motion_cut` 1 enabling motion must not rebuild cluster."""
    return ("attend/rollout", "background/keep") + (("motion/moving",) if p.motion_cut < 1 else ())


STAGE = Stage(
    name="cluster",
    params=Params,
    reads=("attend/grid_shape", "attend/feats", "frames/episode_index", "frames/frame_index"),
    optional_reads=("attend/rollout", "background/keep", "motion/moving"),
    uses_optional=uses_optional,
    writes=("cluster/labels", "cluster/n_objects", "cluster/eigvals"),
    helpers=("stages.spectral", "pipeline.models.devices"),
    compute=compute,
    version="2",
    doc="Spectral clustering of rollout-profile affinity over kept patches, k by kNN-graph eigengap.",
)
