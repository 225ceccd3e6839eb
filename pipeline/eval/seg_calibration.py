"""Calibration rows of `soft eval-seg`: the methods again with parts of the answer given.

A table of method scores alone cannot tell a weak method from a broken harness or an
impossible target. These rows can:

    SOFT oracle k           cluster with k = the frame's ground-truth object count
    SOFT oracle fg          cluster the patches that are ground-truth foreground
    SOFT oracle fg+k        both
    ODIN oracle k           k-means with k = objects + 1 (ODIN partitions the whole frame,
                            so background is one more segment)
    MaskCut oracle k        as many cuts as objects
    GT patches              the ground truth itself at patch resolution: the ceiling any
                            patch-level method can reach at this backbone's grid
    GT patches + CRF at     the same through the CRF with its spatial widths at MaskCut's
    MaskCut's scale         scale: MaskCut runs its CRF on frames resized to 480 px, where
                            refine's widths (MaskCut's) were set, so on 224-px frames they
                            are 2x wider than MaskCut's. SOFT's own masks hardly change with
                            them, but the ground truth's small objects do: the ceiling is the
                            higher of the two "GT patches + CRF" rows (docs/discovery.md)

and one ablation, no oracle involved:

    SOFT feature affinity   SOFT with the clipped cosine of the patch features in place
                            of the rollout (what `cluster` does for backbones without
                            attention): rollout-only versus feature affinity

Each row is scored at patch level and, through the same dense CRF as SOFT (`refine`'s
parameters), as pixel masks ("+ CRF"), so baselines get the refinement SOFT gets.

Ground truth at patch level: a patch is foreground when at least half its pixels are;
its id is the majority id of its pixels. An object counts towards the frame's k when it
covers at least half a patch's worth of pixels: smaller objects cannot be a cluster.
All compute is the stages' own code (`stages.cluster`, `stages.odin`, `stages.maskcut`,
`stages.refine`) with the run's parameters, so a calibration row differs from its
method's row only in what the oracle supplies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stages import cluster, maskcut, odin, refine


@dataclass(frozen=True)
class PatchTruth:
    """Ground truth reduced to the patch grid: (F, gh, gw) fg fraction and majority id, (F,) k."""

    fg_fraction: np.ndarray
    ids: np.ndarray
    n_objects: np.ndarray


def patch_truth(gt: np.ndarray, grid: tuple[int, int]) -> PatchTruth:
    """Reduce (F, H, W) ground-truth ids to the (gh, gw) patch grid (see module doc)."""
    f, h, w = gt.shape
    gh, gw = grid
    rows = np.minimum((np.arange(h) * gh) // h, gh - 1)
    cols = np.minimum((np.arange(w) * gw) // w, gw - 1)
    cell = (rows[:, None] * gw + cols[None, :]).reshape(-1)  # patch of each pixel
    n_cells = gh * gw
    pixels_per_patch = h * w / n_cells
    fg = np.zeros((f, n_cells))
    ids = np.zeros((f, n_cells), dtype=np.int64)
    n_obj = np.zeros(f, dtype=np.int64)
    for i in range(f):
        g = gt[i].reshape(-1).astype(np.int64)
        n_ids = int(g.max()) + 1
        counts = np.zeros((n_cells, n_ids))
        np.add.at(counts, (cell, g), 1)
        fg[i] = counts[:, 1:].sum(axis=1) / counts.sum(axis=1)
        ids[i] = counts.argmax(axis=1)
        sizes = np.bincount(g, minlength=n_ids)[1:]
        n_obj[i] = int((sizes >= 0.5 * pixels_per_patch).sum())
    return PatchTruth(fg.reshape(f, gh, gw), ids.reshape(f, gh, gw), n_obj)


def soft_labels(
    rollout: np.ndarray, keep: np.ndarray, grid: tuple[int, int], p: cluster.Params, k: np.ndarray | None
) -> np.ndarray:
    """SOFT's patch labels (F, gh, gw) with the given keep masks and, where given, a fixed k per frame."""
    out = []
    for i in range(rollout.shape[0]):
        pi = p
        if k is not None:
            ki = int(max(1, k[i]))
            pi = dataclasses.replace(p, k_min=ki, k_max=ki)
        lab, _ = cluster.cluster_frame(np.asarray(rollout[i], np.float32), keep[i], grid[0], grid[1], pi)
        out.append(lab.reshape(grid))
    return np.stack(out)


def odin_labels(keys: np.ndarray, grid: tuple[int, int], p: odin.OdinParams, k: np.ndarray) -> np.ndarray:
    return np.stack(
        [
            odin.frame_labels(dataclasses.replace(p, k=int(min(127, k[i] + 1))), keys[i].astype(np.float32))
            .reshape(grid)
            .astype(np.int64)
            for i in range(keys.shape[0])
        ]
    )


def maskcut_labels(
    keys: np.ndarray, grid: tuple[int, int], p: maskcut.MaskCutParams, k: np.ndarray
) -> np.ndarray:
    return np.stack(
        [
            maskcut.frame_labels(dataclasses.replace(p, max_objects=int(max(1, k[i]))), keys[i], grid).astype(
                np.int64
            )
            for i in range(keys.shape[0])
        ]
    )


MASKCUT_FRAME = 480  # MaskCut's frame side for its CRF (CutLER maskcut.py, fixed_size)


def at_maskcut_scale(p: refine.Params, height: int, width: int) -> refine.Params:
    """`p` with its CRF widths scaled from MaskCut's 480-px frames to a (height, width) frame."""
    f = max(height, width) / MASKCUT_FRAME
    return dataclasses.replace(p, gauss_sxy=p.gauss_sxy * f, bilat_sxy=p.bilat_sxy * f)


MASKCUT_SRGB = 5.0  # MaskCut's bilateral colour std (CutLER crf.py, Bi_RGB_STD); refine's is 10


def maskcut_own_crf(p: refine.Params, height: int, width: int) -> refine.Params:
    """MaskCut's own CRF on a (height, width) frame: its widths at its 480-px scale, its colour std.

    refine's other weights, widths and iterations are CutLER's already; only the colour std was
    tuned for SOFT (docs/discovery.md, "refine").
    """
    return dataclasses.replace(at_maskcut_scale(p, height, width), bilat_srgb=MASKCUT_SRGB)


def crf_masks(images: np.ndarray, labels: np.ndarray, p: refine.Params) -> np.ndarray:
    """Pixel masks (F, H, W) from patch labels by `refine`'s dense CRF."""
    return np.stack([refine.crf_frame(images[i], labels[i], p) for i in range(labels.shape[0])])


@dataclass(frozen=True)
class Inputs:
    """The store arrays of the scored frames that the calibration rows need."""

    images: np.ndarray  # (F, H, W, 3) u8
    rollout: np.ndarray | None  # (F, N, N), None when attend stored no rollout
    feats: np.ndarray  # (F, N, D)
    keys: np.ndarray  # (F, N, Dk)
    keep: np.ndarray  # (F, N) bool, all True when background removal is off
    grid: tuple[int, int]


def calibration_rows(
    x: Inputs, truth: PatchTruth, params: Callable[[str], object]
) -> list[tuple[str, np.ndarray]]:
    """(row name, labels) for every calibration row; labels are patch (F, gh, gw) or pixel (F, H, W)."""
    cp, rp = params("cluster"), params("refine")
    affinity_source = x.rollout if x.rollout is not None else cluster.feature_similarity(x.feats)
    oracle_fg = (truth.fg_fraction >= 0.5).reshape(len(truth.n_objects), -1)
    k = truth.n_objects
    rows: list[tuple[str, np.ndarray]] = []

    def add(name: str, labels: np.ndarray) -> None:
        rows.append((f"{name} (patch)", labels))
        rows.append((f"{name} + CRF", crf_masks(x.images, labels, rp)))

    if x.rollout is not None:
        add(
            "SOFT feature affinity",
            soft_labels(cluster.feature_similarity(x.feats), x.keep, x.grid, cp, None),
        )
    add("SOFT oracle k", soft_labels(affinity_source, x.keep, x.grid, cp, k))
    add("SOFT oracle fg", soft_labels(affinity_source, oracle_fg, x.grid, cp, None))
    add("SOFT oracle fg+k", soft_labels(affinity_source, oracle_fg, x.grid, cp, k))
    add("ODIN oracle k", odin_labels(x.keys, x.grid, params("odin"), k))
    add("MaskCut oracle k", maskcut_labels(x.keys, x.grid, params("maskcut"), k))
    gt_patches = np.where(truth.fg_fraction >= 0.5, truth.ids, 0)
    add("GT patches", gt_patches)
    maskcut_widths = at_maskcut_scale(rp, *x.images.shape[1:3])
    rows.append(("GT patches + CRF at MaskCut's scale", crf_masks(x.images, gt_patches, maskcut_widths)))
    return rows
