"""What background removal kept, against the ground truth: eval-seg's diagnosis of the first stage.

FG-ARI ignores ground-truth background, so furniture that survives background removal
costs nothing there directly; it costs clusters (k is bounded) and merges with the
objects it touches. This module measures it: on the patch grid, a patch is an object
patch when at least half its pixels are ground-truth objects and furniture when none
are. Per scene that `background` found, it reports the share of each that was kept,
and draws the two score distributions with the scene's threshold, which is how a
wrong cut shows (docs/discovery.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SceneKeep:
    scene: int
    frames: int
    threshold: float
    object_kept: float  # share of object patches kept
    furniture_kept: float  # share of furniture patches kept
    object_scores: np.ndarray
    furniture_scores: np.ndarray

    def line(self) -> str:
        return (
            f"background, scene {self.scene} ({self.frames} frames, threshold {self.threshold:+.3f}): "
            f"kept {self.object_kept:.0%} of object patches, {self.furniture_kept:.0%} of furniture patches"
        )


def scene_keep(
    fg_fraction: np.ndarray, keep: np.ndarray, score: np.ndarray, scene: np.ndarray, thresholds: np.ndarray
) -> list[SceneKeep]:
    """Per scene: kept shares of object and furniture patches. fg_fraction, keep, score: (F, N)."""
    obj, furniture = fg_fraction >= 0.5, fg_fraction == 0
    out = []
    for s in np.unique(scene):
        rows = scene == s
        o, f = obj[rows], furniture[rows]
        out.append(
            SceneKeep(
                int(s),
                int(rows.sum()),
                float(thresholds[min(int(s), thresholds.size - 1)]),
                float(keep[rows][o].mean()) if o.any() else float("nan"),
                float(keep[rows][f].mean()) if f.any() else float("nan"),
                score[rows][o],
                score[rows][f],
            )
        )
    return out


def plot_scene_scores(scenes: list[SceneKeep], title: str, path: Path) -> Path:
    """Histograms of object and furniture patch scores per scene, with the threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scenes), figsize=(4 * len(scenes), 3), squeeze=False)
    for ax, s in zip(axes[0], scenes):
        values = np.concatenate([s.object_scores, s.furniture_scores])
        bins = np.linspace(float(values.min()), float(values.max()), 50) if values.size else 10
        ax.hist(s.furniture_scores, bins=bins, alpha=0.6, label="furniture", density=True)
        ax.hist(s.object_scores, bins=bins, alpha=0.6, label="objects", density=True)
        ax.axvline(s.threshold, color="k", linestyle="--", label="threshold")
        ax.set_title(
            f"scene {s.scene}: kept {s.object_kept:.0%} obj / {s.furniture_kept:.0%} furn.", fontsize=9
        )
        ax.set_xlabel("backgroundness score (kept when <= threshold)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
