"""The per-frame loop the key-based baselines (odin, maskcut) share: check, label, count."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def check_key_frames(stage: str, keys: np.ndarray, grid: np.ndarray) -> tuple[int, int]:
    """The chunk's (gh, gw); every frame's grid must fit the key patches and its keys be finite."""
    f = keys.shape[0]
    gh, gw = (int(v) for v in grid[0]) if f else (0, 0)
    for i in range(f):
        if tuple(int(v) for v in grid[i]) != (gh, gw) or keys.shape[1] != gh * gw:
            raise ValueError(
                f"{stage}: chunk frame {i}: attend/grid_shape {tuple(grid[i])} does not fit "
                f"{keys.shape[1]} key patches (first frame's grid {gh}x{gw})"
            )
        if not np.isfinite(keys[i]).all():
            raise ValueError(f"{stage}: chunk frame {i}: attend/keys has non-finite values")
    return gh, gw


def key_label_arrays(stage: str, labels: np.ndarray) -> dict[str, np.ndarray]:
    """`<stage>/labels` (F, gh, gw) int8 and `<stage>/n_objects` (F,) int16 from a chunk's labels."""
    labels = np.asarray(labels, np.int8)
    n_objects = labels.reshape(labels.shape[0], -1).max(axis=1, initial=0).astype(np.int16)
    return {f"{stage}/labels": labels, f"{stage}/n_objects": n_objects}


def label_key_frames(
    stage: str,
    keys: np.ndarray,
    grid: np.ndarray,
    frame_labels: Callable[[np.ndarray, tuple[int, int]], np.ndarray],
) -> dict[str, np.ndarray]:
    """Run `frame_labels(keys (N, Dk) float32, (gh, gw)) -> labels` on every frame of a chunk;
    return `<stage>/labels` (F, gh, gw) int8 and `<stage>/n_objects` (F,) int16."""
    gh, gw = check_key_frames(stage, keys, grid)
    labels = np.zeros((keys.shape[0], gh, gw), np.int8)
    for i in range(keys.shape[0]):
        labels[i] = np.asarray(frame_labels(keys[i].astype(np.float32), (gh, gw))).reshape(gh, gw)
    return key_label_arrays(stage, labels)
