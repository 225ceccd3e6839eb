"""`motion`: which patches hold something that moves, against the episode's still picture.

A manipulation video supplies a cue that no single frame has. The camera of an episode is
fixed and the furniture is still, so the per-pixel median over frames spread across the
episode is the scene without what moves: the arm passes every place only for a while, and
so does a carried object. A patch whose pixels differ from that median in this frame holds
something that is not where it usually is, which furniture never does.

Measured on the tuning and validation scenes (docs/discovery.md): 74-99% of the arm's and
the gripper's patches are moving in a frame, 0-4% of the furniture's (shadows), and 0-3% of
an object that stays put (a nail box, a button box, a cube under the gripper). So the cue
tells the robot from what it works on, and what was carried from what was not; it does not
tell a still object from the table, which is why `background` does not use it alone.

`track` reads `motion/moving` when this stage is on (`motion.enabled=true`, off by default):
two segments that touch in a frame and both move there are one body in that frame, so the
arm's rod and the hand the rollout tells apart share an id. That lifts sim_pickupcup's tracked
FG-ARI from 0.586 to 0.639 and drops mw_hammer's from 0.817 to 0.590, where the hammer rides
in the gripper for most of the episode and joins the arm (docs/discovery.md, "track"); hence
off. `cluster` can read it too (`cluster.motion_cut` < 1, off by default): the cut lifts
pickupcup and splits an arm whose base stays still.

**The still picture** (`reference`). The plain per-pixel median holds the arm wherever it
hovers for more than half of the samples; its textureless interior then reads "still".
`background` (the default) takes each cell's median over only the samples in which background
removal dropped its patch, so the arm, which removal keeps, never enters it; a cell kept in
every sample (an object that never moves, furniture removal keeps) falls back to the plain
median and so reads still, as it should.

**No video, no cue.** A frame in which most pixels changed (a moved camera, a light switched)
has no cue: its row is NaN. An "episode" whose consecutive frames differ in most cells is no
video of a fixed camera at all (shapestacks_sim's batches of independent renders: 66% of cells
a step, against 2-4% on the robot videos): every row of it is NaN. The fit therefore samples
each frame with the one after it.

Online features (a rollout's new episode) have no still picture (`fit_per_episode`), so they
leave this stage out; they refuse a store whose cluster read it (`pipeline/consumers/online.py`).

The still picture is taken over `samples` frames spread over each episode (`fit`), at `cells`
cells per patch side, so the state is small: one (gh·cells, gw·cells, 3) picture an episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.errors import ConfigError
from pipeline.core.stage import Arrays, FitContext, Stage, param


@dataclass(frozen=True)
class Params:
    enabled: bool = param(
        False,
        help="find moving patches against each episode's still picture, for track's moving bodies "
        "(off by default: they join a carried object to the arm; docs/discovery.md)",
    )
    samples: int = param(12, help="frames spread over each episode that the median is taken over")
    cells: int = param(7, help="cells per patch side the pictures are compared at (area-averaged)")
    pixel_threshold: float = param(
        12.0, help="a cell has changed when a colour channel differs from the median by more (0-255)"
    )
    max_changed: float = param(
        0.6, help="a frame with more changed cells than this fraction has no cue (camera moved)"
    )
    max_step_change: float = param(
        0.25,
        help="an episode whose consecutive frames differ in more than this fraction of cells (median "
        "over the sampled pairs) is not a video of a fixed camera: no cue for any of its frames",
    )
    reference: Literal["median", "background"] = param(
        "background",
        help="the still picture: 'median' of the sampled frames, or 'background', the median of only "
        "the samples in which background removal dropped the patch (the arm never enters it), the "
        "plain median where no sample did",
    )

    def __post_init__(self) -> None:
        if self.samples < 1 or self.cells < 1:
            raise ConfigError("motion.samples and motion.cells must be >= 1")
        if not 0 < self.pixel_threshold < 255:
            raise ConfigError(f"motion.pixel_threshold must be in (0, 255), got {self.pixel_threshold}")
        if not 0 < self.max_changed <= 1:
            raise ConfigError(f"motion.max_changed must be in (0, 1], got {self.max_changed}")
        if not 0 < self.max_step_change <= 1:
            raise ConfigError(f"motion.max_step_change must be in (0, 1], got {self.max_step_change}")
        if self.reference not in ("median", "background"):
            raise ConfigError(f"motion.reference must be 'median' or 'background', got {self.reference!r}")


def select_fit_frames(p: Params, ctx: FitContext) -> np.ndarray:
    """`samples` frames evenly spread over every episode (all of a shorter one), each with the
    frame after it, so the fit can tell a video from a batch of unrelated pictures."""
    picks = []
    for a, b in zip(ctx.episode_from, ctx.episode_to):
        if b > a:
            spread = np.unique(np.linspace(a, b - 1, min(p.samples, b - a)).round().astype(np.int64))
            picks.append(np.unique(np.concatenate([spread, np.minimum(spread + 1, b - 1)])))
    return np.concatenate(picks) if picks else np.zeros(0, dtype=np.int64)


def pictures(images: np.ndarray, grid: tuple[int, int], cells: int) -> np.ndarray:
    """(F, gh·cells, gw·cells, 3) float32 area averages of (F, H, W, 3) uint8 frames."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    x = F.adaptive_avg_pool2d(x, (grid[0] * cells, grid[1] * cells))
    return x.permute(0, 2, 3, 1).numpy()


def _grid(grid_shape: np.ndarray) -> tuple[int, int]:
    g = np.asarray(grid_shape).reshape(-1, 2)
    return (int(g[:, 0].max()), int(g[:, 1].max())) if g.size else (0, 0)


def still_picture(pics: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    """Per cell, the median over the samples in which it is background (`background`: (S, h, w)
    bool at cell resolution), and over all samples where it never is; None: the plain median."""
    plain = np.median(pics, axis=0)
    if background is None:
        return plain
    masked = np.where(background[..., None], pics, np.nan)
    seen = background.any(axis=0)[..., None]
    with np.errstate(all="ignore"):
        only_background = np.nanmedian(np.where(seen, masked, 0.0), axis=0)
    return np.where(seen, only_background, plain)


def step_change(pics: np.ndarray, frame_index: np.ndarray, threshold: float) -> float:
    """Median fraction of cells that change from a frame to the next one, over the consecutive
    pairs among `pics`; 0 when there is none. A fixed camera's video changes 2-4% of its cells a
    step (the arm), a batch of unrelated pictures 66% (docs/discovery.md)."""
    order = np.argsort(frame_index, kind="stable")
    f, x = np.asarray(frame_index)[order], pics[order]
    pairs = np.flatnonzero(np.diff(f) == 1)
    if pairs.size == 0:
        return 0.0
    changed = np.abs(x[pairs + 1] - x[pairs]).max(-1) > threshold
    return float(np.median(changed.mean((1, 2))))


def fit(p: Params, inputs: Arrays) -> dict[str, np.ndarray]:
    """Per episode, the still picture of its sampled frames, and whether it is a video at all."""
    episodes = np.asarray(inputs["frames/episode_index"])
    frame_index = np.asarray(inputs["frames/frame_index"])
    grid = _grid(inputs["attend/grid_shape"])
    keep = inputs.get("background/keep") if p.reference == "background" else None
    ids = np.unique(episodes)
    medians = np.zeros((ids.size, grid[0] * p.cells, grid[1] * p.cells, 3), dtype=np.uint8)
    video = np.zeros(ids.size, dtype=bool)
    for i, e in enumerate(ids):
        rows = np.flatnonzero(episodes == e)
        pics = pictures(inputs["frames/image"][rows], grid, p.cells)
        video[i] = step_change(pics, frame_index[rows], p.pixel_threshold) <= p.max_step_change
        background = None
        if keep is not None:
            dropped = ~np.asarray(keep[rows], dtype=bool)[:, : grid[0] * grid[1]].reshape(-1, *grid)
            background = dropped.repeat(p.cells, axis=1).repeat(p.cells, axis=2)
        medians[i] = still_picture(pics, background).round()
    return {"episodes": ids.astype(np.int64), "median": medians, "video": video}


def moving_fraction(frames: np.ndarray, median: np.ndarray, grid: tuple[int, int], p: Params) -> np.ndarray:
    """(F, gh·gw) fraction of each patch's cells that differ from `median`; NaN rows for frames
    in which more than `max_changed` of all cells did (no cue)."""
    gh, gw = grid
    changed = np.abs(pictures(frames, grid, p.cells) - median.astype(np.float32)).max(-1) > p.pixel_threshold
    per_patch = changed.reshape(-1, gh, p.cells, gw, p.cells).mean((2, 4)).reshape(-1, gh * gw)
    per_patch[changed.mean((1, 2)) > p.max_changed] = np.nan
    return per_patch


def compute(p: Params, inputs: Arrays, state: Arrays) -> dict[str, np.ndarray]:
    episodes = np.asarray(inputs["frames/episode_index"])
    frames = np.asarray(inputs["frames/frame_index"])
    grid = _grid(inputs["attend/grid_shape"])
    known = np.asarray(state["episodes"])
    medians = np.asarray(state["median"])
    video = np.asarray(state["video"], dtype=bool) if "video" in state else None
    if medians.shape[1:3] != (grid[0] * p.cells, grid[1] * p.cells):
        raise ValueError(
            f"motion: the fitted pictures are {medians.shape[1:3]} but the patch grid {grid} at "
            f"{p.cells} cells a patch needs {(grid[0] * p.cells, grid[1] * p.cells)}; rerun the stage"
        )
    out = np.zeros((episodes.size, grid[0] * grid[1]), dtype=np.float16)
    for e in np.unique(episodes):
        rows = np.flatnonzero(episodes == e)
        at = np.searchsorted(known, e)
        if at >= known.size or known[at] != e:
            raise ValueError(
                f"motion: episode {int(e)} (frame {int(frames[rows[0]])}) is not in the fit; rerun the stage"
            )
        if video is not None and not video[at]:
            out[rows] = np.nan  # not a video: nothing is still, so nothing moves either
            continue
        out[rows] = moving_fraction(np.asarray(inputs["frames/image"][rows]), medians[at], grid, p)
    return {"motion/moving": out}


def summary(arrays: Arrays) -> str:
    moving = np.asarray(arrays["motion/moving"], dtype=np.float32)
    no_cue = np.isnan(moving).all(axis=1) if moving.size else np.zeros(0, bool)
    n_eps = int(np.asarray(arrays["motion/fit/episodes"]).size)
    share = float((moving[~no_cue] >= 0.5).mean()) if (~no_cue).any() else 0.0
    line = f"median pictures of {n_eps} episodes; {share:.1%} of patches moving"
    if no_cue.any():
        line += f"; {int(no_cue.sum())} frames without a cue (most of the picture changed)"
    return line


STAGE = Stage(
    name="motion",
    params=Params,
    reads=("frames/image", "frames/episode_index", "frames/frame_index", "attend/grid_shape"),
    optional_reads=("background/keep",),
    writes=("motion/moving",),
    compute=compute,
    fit=fit,
    fit_reads=(
        "frames/image",
        "frames/episode_index",
        "frames/frame_index",
        "attend/grid_shape",
        "background/keep",
    ),
    select_fit_frames=select_fit_frames,
    fit_per_episode=True,  # one still picture per episode: a rollout's new episode has none
    summary=summary,
    summary_reads=("motion/moving", "motion/fit/episodes"),
    doc="Fraction of each patch that differs from its episode's median picture (what moves now).",
)
