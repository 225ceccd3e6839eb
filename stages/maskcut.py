"""`maskcut`: MaskCut baseline (CutLER, Wang et al. 2023) — iterative normalised cut on keys.

Per frame, up to `max_objects` times, following CutLER's `maskcut_forward`:

1. affinity W_ij = 1 if cos(key_i, key_j) > tau else eps (1e-5), over all patches,
   with the keys of patches already taken by earlier objects set to zero (CutLER;
   `mask_out="remove"` drops them from the graph instead, which stops a later cut
   from selecting the already-taken region again and returning an empty object);
2. the second-smallest generalised eigenvector x of (D - W) x = λ D x (Ncut's
   relaxation; from stages/spectral.py as D^-1/2 times the L_sym eigenvector);
3. bipartition x > mean(x); seed = argmax |x|; the partition is reversed when the
   seed is not in it or when it holds >= 3 of the 4 grid corners (object-centric
   prior), the seed then being the patch with the largest value on the new side;
4. the object is the connected component (scipy.ndimage.label, 4-connectivity)
   of the foreground that contains the seed (CutLER's rule; `component="largest"`
   takes the largest one instead), minus patches of earlier objects.

CutLER's rejection rules: a cut whose object mostly lies in earlier objects (more
than `max_overlap` of its patches already taken) is rejected, and so is an object
smaller than `min_area` of the frame (tiny fragments). A rejected or empty cut ends
nothing; the next iteration cuts again. Labels are 1..n in order of discovery, 0 =
background.

tau: CutLER's 0.15 is its value for DINO ViT-B/8 keys and is backbone-specific. The
last-layer keys of the embedded DINOv2-S/14 have pairwise cosines of 0.76-0.99 (10th-90th
percentile, mean 0.89-0.90 on the tuning scenes), so at 0.15 the graph is complete and every cut is
arbitrary. ``tau_rule="mean"`` (default) sets tau per frame to the frame's mean pairwise
key cosine: an edge then means "more alike than a random pair of patches of this
frame", which needs no per-backbone constant. ``tau_rule="fixed"`` uses `tau` as given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import ndimage

from pipeline.engine.errors import ConfigError
from pipeline.engine.stage import Arrays, Stage, param
from stages.key_labels import label_key_frames
from stages.odin import unit_rows
from stages.spectral import spectral_embedding

EPS = 1e-5  # CutLER's weight of a below-threshold edge


@dataclass(frozen=True)
class MaskCutParams:
    enabled: bool = param(True, help="compute the MaskCut baseline")
    tau_rule: Literal["mean", "fixed"] = param(
        "mean", help="mean: tau = the frame's mean pairwise key cosine; fixed: `tau`"
    )
    tau: float = param(0.15, help="fixed rule: cosine threshold of the binary affinity (CutLER: 0.15)")
    max_overlap: float = param(0.5, help="reject a cut with more than this fraction inside earlier objects")
    min_area: float = param(0.01, help="reject objects smaller than this fraction of the frame")
    max_objects: int = param(3, help="normalised cuts per frame (CutLER: 3)")
    component: Literal["seed", "largest"] = param(
        "seed", help="connected component kept: the one with the seed (CutLER) or the largest"
    )
    mask_out: Literal["zero", "remove"] = param(
        "zero", help="earlier objects: keys zeroed but kept in the graph (CutLER), or removed from it"
    )

    def __post_init__(self) -> None:
        if not 1 <= self.max_objects <= 127:
            raise ConfigError(f"maskcut.max_objects must be in [1, 127], got {self.max_objects}")
        if self.tau_rule not in ("mean", "fixed"):
            raise ConfigError(f"maskcut.tau_rule must be 'mean' or 'fixed', got {self.tau_rule!r}")
        if not 0 < self.max_overlap <= 1 or not 0 <= self.min_area < 1:
            raise ConfigError("maskcut.max_overlap must be in (0, 1] and maskcut.min_area in [0, 1)")
        if self.component not in ("seed", "largest"):
            raise ConfigError(f"maskcut.component must be 'seed' or 'largest', got {self.component!r}")
        if self.mask_out not in ("remove", "zero"):
            raise ConfigError(f"maskcut.mask_out must be 'remove' or 'zero', got {self.mask_out!r}")


def fiedler_vector(affinity: np.ndarray) -> np.ndarray:
    """Second-smallest generalised eigenvector of (D - W) x = λ D x."""
    _, vecs = spectral_embedding(affinity, 1)
    return vecs[:, 1] / np.sqrt(np.maximum(affinity.sum(axis=1), 1e-12))


def _corners(mask: np.ndarray) -> int:
    return int(mask[0, 0]) + int(mask[0, -1]) + int(mask[-1, 0]) + int(mask[-1, -1])


def cut_once(
    u: np.ndarray, grid: tuple[int, int], tau: float, component: str, free: np.ndarray | None = None
) -> np.ndarray:
    """One MaskCut step on unit keys u (N, Dk): the object's patch mask (gh, gw).

    `free` (N,) bool restricts the cut to patches not yet taken (all when None).
    """
    n = u.shape[0]
    idx = np.arange(n) if free is None else np.nonzero(free)[0]
    if idx.size < 2:
        return np.zeros(grid, bool)
    v = u[idx]
    x = fiedler_vector(np.where(v @ v.T > tau, 1.0, EPS))
    side = x > x.mean()
    fg = np.zeros(n, bool)
    fg[idx[side]] = True
    if _corners(fg.reshape(grid)) >= 3 or not side[int(np.argmax(np.abs(x)))]:
        fg[:] = False
        fg[idx[~side]] = True
        seed = int(idx[np.argmin(x)])
    else:
        seed = int(idx[np.argmax(x)])
    comps, n_comp = ndimage.label(fg.reshape(grid))
    if n_comp == 0:
        return np.zeros(grid, bool)
    if component == "seed":
        keep = comps.reshape(-1)[seed]
    else:
        keep = int(np.argmax(np.bincount(comps.reshape(-1))[1:])) + 1
    return comps == keep


def frame_tau(params: MaskCutParams, u: np.ndarray) -> float:
    """The affinity threshold for one frame's unit keys u (N, Dk)."""
    if params.tau_rule == "fixed" or u.shape[0] < 2:
        return params.tau
    n = u.shape[0]
    total = float((u.sum(axis=0) ** 2).sum())  # sum over all pairs (i, j) of cos, diagonal included
    return (total - float((u * u).sum())) / (n * (n - 1))


def frame_labels(params: MaskCutParams, keys: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Labels (gh, gw), 0 = background, 1..n objects, for one frame's keys (N, Dk)."""
    u = unit_rows(keys.astype(np.float64))
    tau = frame_tau(params, u)
    labels = np.zeros(grid, np.int8)
    taken = np.zeros(grid, bool)
    n = 0
    min_patches = params.min_area * taken.size
    for _ in range(params.max_objects):
        if params.mask_out == "remove":
            cut = cut_once(u, grid, tau, params.component, free=~taken.reshape(-1))
        else:  # CutLER: zero the taken patches' keys, keep them in the graph
            cut = cut_once(np.where(taken.reshape(-1, 1), 0.0, u), grid, tau, params.component)
        obj = cut & ~taken
        if not cut.any() or (cut & taken).sum() > params.max_overlap * cut.sum():
            continue  # CutLER: a cut that mostly re-finds earlier objects is no new object
        if obj.sum() < max(1.0, min_patches):
            continue  # CutLER: tiny masks are rejected
        taken |= obj
        n += 1
        labels[obj] = n
    return labels


def compute(params: MaskCutParams, inputs: Arrays, state: Arrays) -> dict[str, np.ndarray]:
    return label_key_frames(
        "maskcut", inputs["attend/keys"], inputs["attend/grid_shape"], lambda x, g: frame_labels(params, x, g)
    )


STAGE = Stage(
    name="maskcut",
    params=MaskCutParams,
    reads=("attend/keys", "attend/grid_shape"),
    writes=("maskcut/labels", "maskcut/n_objects"),
    helpers=("stages.key_labels", "stages.odin", "stages.cluster", "stages.spectral"),
    compute=compute,
    version="2",
    doc="baseline: CutLER's MaskCut (iterative normalised cut on last-layer keys)",
)
