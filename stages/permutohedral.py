"""Dense-CRF mean field on a permutohedral lattice, in batched torch (any device).

The algorithm is pydensecrf's (Krähenbühl & Koltun 2011, with the lattice of Adams, Baek
& Davis 2010): each Gaussian kernel over pixel features (position, or position and
colour) is applied by splatting values onto the vertices of a permutohedral lattice,
blurring along its d + 1 axes with [1/2, 1, 1/2], and slicing back, with the kernel's
symmetric normalisation. The steps are written as whole-tensor operations (sorts,
searchsorted, sparse CSR matmuls for splat and slice) instead of pydensecrf's per-pixel
C++ loops, so that

- many frames run as one batch: a frame id is part of every lattice key, so frames never
  share a vertex;
- the work runs on the backbone's device (CUDA) as well as on the CPU;
- the Python interpreter lock is released inside each operation, whereas pydensecrf
  holds it for the whole inference and so serialises with every other stage's thread.

`tests/stages/test_permutohedral.py` checks the mean field against pydensecrf's. Memory
grows with the batch: 16 frames at 224 px add about 1.2 GB of peak RSS on the CPU.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Lattice:
    """A built lattice: where each point splats, and each vertex's blur neighbours."""

    splat: torch.Tensor  # sparse CSR (M+1, P): barycentric weight of point p on vertex m (row 0: none)
    slice: torch.Tensor  # sparse CSR (P, M+1): the transpose
    blur: torch.Tensor  # (d+1, 2, M) long: both neighbours' index + 1 along each axis (0: none)
    dim: int


def build_lattice(features: torch.Tensor, group: torch.Tensor) -> Lattice:
    """The lattice of points with `features` (P, d) float32 (already divided by each kernel's
    standard deviation); `group` (P,) long keeps points of different groups (frames) apart."""
    n_points, d = features.shape
    device = features.device
    down = 1.0 / (d + 1)
    inv_std = math.sqrt(2.0 / 3.0) * (d + 1)
    i = torch.arange(d, device=device, dtype=torch.float32)
    cf = features.float() * (inv_std / torch.sqrt((i + 2) * (i + 1)))
    if n_points and not float(cf.abs().max()) < 2**22:  # float32 must resolve lattice units
        raise ValueError("permutohedral lattice: features are non-finite or too large (a kernel std near 0?)")
    # Elevate onto the hyperplane x . 1 = 0 of R^(d+1) (Adams et al. 2010, p. 5).
    suffix = torch.cat([cf.flip(1).cumsum(1).flip(1), cf.new_zeros(n_points, 1)], dim=1)  # (P, d+1)
    elevated = suffix.clone()
    elevated[:, 1:] -= torch.arange(1, d + 1, device=device, dtype=torch.float32) * cf
    # The nearest remainder-0 lattice point, then the simplex the point lies in (its ranks).
    v = elevated * down
    up, dn = torch.ceil(v) * (d + 1), torch.floor(v) * (d + 1)
    rem0 = torch.where(up - elevated < elevated - dn, up, dn).long()
    total = rem0.sum(1) // (d + 1)
    diff = elevated - rem0
    # rank: position in the descending order of `diff`, ties to the lower coordinate (stable sort).
    by_diff = torch.sort(diff, dim=1, descending=True, stable=True).indices
    rank = torch.empty_like(by_diff)
    rank.scatter_(1, by_diff, torch.arange(d + 1, device=device).expand(n_points, d + 1))
    rank += total[:, None]
    low, high = rank < 0, rank > d
    rank = rank + (d + 1) * low - (d + 1) * high
    rem0 = rem0 + (d + 1) * low - (d + 1) * high
    # Barycentric coordinates (p. 10).
    v = (elevated - rem0) * down
    bary = torch.zeros(n_points, d + 2, device=device)
    bary.scatter_add_(1, d - rank, v)
    bary.scatter_add_(1, d - rank + 1, -v)
    bary[:, 0] += 1.0 + bary[:, d + 1]
    # Vertex r of a point has key rem0[:d] + canonical[r, rank[:d]] (the (d+1)-th coordinate is
    # implied), plus the point's group. Keys are coded mixed-radix into one int64; the code is
    # linear in the key, so a blur neighbour (key -+ 1, the axis +- d) is the code plus a constant.
    rem0 = torch.cat([rem0[:, :d], group.long()[:, None]], dim=1)  # (P, d+1): d coordinates, group
    margin = 2 * (d + 1)  # canonical offsets (<= d) plus one blur step (<= d + 1)
    lo = rem0.amin(0) - margin
    lo[d] = rem0[:, d].min()
    span = rem0.amax(0) - lo + margin + 1
    span[d] = rem0[:, d].max() - lo[d] + 1
    if float(torch.log2(span.double()).sum()) >= 62:
        raise ValueError("permutohedral lattice: features span too wide a range for 64-bit keys")
    strides = torch.ones_like(span)
    strides[1:] = torch.cumprod(span, 0)[:-1]
    base = ((rem0 - lo) * strides).sum(1)  # (P,)
    # canonical[r, k] = r - (d+1) [k > d - r], so sum_i stride_i canonical[r, rank_i] is
    # r * sum(strides) - (d+1) * (the strides of the coordinates ranked above d - r).
    per = torch.zeros(n_points, d + 2, dtype=torch.long, device=device)  # stride by rank; 0: implied
    per.scatter_(1, rank[:, :d], strides[:d].expand(n_points, d))
    above = per.flip(1).cumsum(1).flip(1)  # above[:, m] = sum of per[:, m:]
    r = torch.arange(d + 1, device=device)
    offsets = r * int(strides[:d].sum()) - (d + 1) * above[:, d + 1 - r]  # (P, d+1)
    codes = (base[:, None] + offsets).reshape(-1)  # (P * (d+1),)
    # One stable sort of the codes names the vertices and groups the points by vertex for the splat.
    sorted_codes, order = torch.sort(codes, stable=True)
    first = torch.ones_like(sorted_codes, dtype=torch.bool)
    first[1:] = sorted_codes[1:] != sorted_codes[:-1]
    vertex_of_sorted = torch.cumsum(first, 0) - 1
    uniq = sorted_codes[first]
    n_vertices = uniq.numel()
    vertex = torch.empty_like(vertex_of_sorted)
    vertex[order] = vertex_of_sorted
    blur = torch.empty(d + 1, 2, n_vertices, dtype=torch.long, device=device)
    for axis in range(d + 1):
        step = -int(strides[:d].sum()) + ((d + 1) * int(strides[axis]) if axis < d else 0)
        for side, delta in ((0, step), (1, -step)):
            code = uniq + delta
            pos = torch.searchsorted(uniq, code).clamp_(max=n_vertices - 1)
            blur[axis, side] = torch.where(uniq[pos] == code, pos + 1, 0)
    # Sparse CSR operators, row/column 0 being the "no vertex" slot: splat (M+1, P) and slice (P, M+1).
    with warnings.catch_warnings():  # torch: "sparse CSR support is in beta", "invariant checks disabled"
        warnings.filterwarnings("ignore", message="Sparse", category=UserWarning)
        weights = bary[:, : d + 1].reshape(-1)
        counts = torch.bincount(vertex_of_sorted, minlength=n_vertices)
        splat_rows = torch.cat([counts.new_zeros(2), torch.cumsum(counts, 0)])
        splat = torch.sparse_csr_tensor(
            splat_rows, order // (d + 1), weights[order], (n_vertices + 1, n_points), check_invariants=False
        )
        cols, within = torch.sort(vertex.view(n_points, d + 1) + 1, dim=1)
        slice_rows = torch.arange(0, n_points * (d + 1) + 1, d + 1, device=device)
        slice_ = torch.sparse_csr_tensor(
            slice_rows,
            cols.reshape(-1),
            weights.view(n_points, d + 1).gather(1, within).reshape(-1),
            (n_points, n_vertices + 1),
            check_invariants=False,
        )
    return Lattice(splat, slice_, blur, d)


def lattice_filter(lattice: Lattice, values: torch.Tensor) -> torch.Tensor:
    """(P, C) -> (P, C): the values blurred by the lattice's Gaussian (splat, blur, slice)."""
    grid = lattice.splat @ values
    for axis in range(lattice.dim + 1):
        n1, n2 = lattice.blur[axis]
        blurred = grid.clone()
        blurred[1:] += 0.5 * (grid[n1] + grid[n2])
        grid = blurred
    alpha = 1.0 / (1.0 + 2.0 ** (-lattice.dim))
    return (lattice.slice @ grid) * alpha


@dataclass(frozen=True)
class Kernel:
    """One Potts pairwise term: a lattice, its symmetric normalisation, and its weight."""

    lattice: Lattice
    norm: torch.Tensor  # (P, 1)
    weight: float

    @classmethod
    def build(cls, features: torch.Tensor, group: torch.Tensor, weight: float) -> Kernel:
        lattice = build_lattice(features, group)
        ones = features.new_ones(features.shape[0], 1)
        norm = 1.0 / torch.sqrt(lattice_filter(lattice, ones) + 1e-20)
        return cls(lattice, norm, weight)

    def message(self, q: torch.Tensor) -> torch.Tensor:
        return self.weight * lattice_filter(self.lattice, (q * self.norm).contiguous()) * self.norm


def mean_field(unary: torch.Tensor, kernels: list[Kernel], n_iter: int) -> torch.Tensor:
    """(P, L) label marginals after `n_iter` mean-field steps from unary energies (P, L)."""
    q = _softmax_rows(-unary)
    for _ in range(n_iter):
        energy = -unary
        for kernel in kernels:
            energy = energy + kernel.message(q)
        q = _softmax_rows(energy)
    return q


def _softmax_rows(x: torch.Tensor) -> torch.Tensor:
    # torch's CPU softmax over a short last axis is ~20x slower than over the first of the transpose.
    return torch.softmax(x.t().contiguous(), dim=0).t()


def pixel_features(
    images: torch.Tensor, sxy: float, srgb: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel kernel features of F frames (F, H, W, 3), row-major as pydensecrf orders them:
    (x, y) / sxy, and with `srgb` also (r, g, b) / srgb. Returns (features (F*H*W, d), frame ids)."""
    n_frames, height, width = images.shape[:3]
    device = images.device
    y, x = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32),
        torch.arange(width, device=device, dtype=torch.float32),
        indexing="ij",
    )
    feats = torch.stack([x, y], dim=-1).reshape(1, height * width, 2).expand(n_frames, -1, -1) / sxy
    if srgb is not None:
        rgb = images.float().reshape(n_frames, height * width, 3) / srgb
        feats = torch.cat([feats, rgb], dim=2)
    group = torch.arange(n_frames, device=device).repeat_interleave(height * width)
    return feats.reshape(n_frames * height * width, -1), group
