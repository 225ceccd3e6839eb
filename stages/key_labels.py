"""The per-frame loop the key-based baselines (odin, maskcut) share: check, label, count."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def label_key_frames(
    stage: str,
    keys: np.ndarray,
    grid: np.ndarray,
    frame_labels: Callable[[np.ndarray, tuple[int, int]], np.ndarray],
) -> dict[str, np.ndarray]:
    """Run `frame_labels(keys (N, Dk) float32, (gh, gw)) -> labels` on every frame of a chunk;
    return `<stage>/labels` (F, gh, gw) int8 and `<stage>/n_objects` (F,) int16."""
    f = keys.shape[0]
    gh, gw = (int(v) for v in grid[0]) if f else (0, 0)
    labels = np.zeros((f, gh, gw), np.int8)
    n_objects = np.zeros(f, np.int16)
    for i in range(f):
        if tuple(int(v) for v in grid[i]) != (gh, gw) or keys.shape[1] != gh * gw:
            raise ValueError(
                f"{stage}: chunk frame {i}: attend/grid_shape {tuple(grid[i])} does not fit "
                f"{keys.shape[1]} key patches (first frame's grid {gh}x{gw})"
            )
        x = keys[i].astype(np.float32)
        if not np.isfinite(x).all():
            raise ValueError(f"{stage}: chunk frame {i}: attend/keys has non-finite values")
        labels[i] = np.asarray(frame_labels(x, (gh, gw))).reshape(gh, gw)
        n_objects[i] = labels[i].max()
    return {f"{stage}/labels": labels, f"{stage}/n_objects": n_objects}
