"""What the array-file sources (robomimic HDF5, diffusion_policy zarr) share: keys that name
datasets inside an episode, state vectors concatenated from several of them, and the checks that
make a bad file fail with its name, episode and frame rather than deep inside the pipeline."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from pipeline.sources.base import SourceError


def key_list(value: str | Sequence[str] | None, option: str) -> list[str]:
    """A registry key option (one path or a list of paths) as a list; [] when unset."""
    if value is None or value == "":
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, list | tuple) and all(isinstance(v, str) and v for v in value):
        return list(value)
    raise SourceError(f"{option} must be a key or a list of keys, got {value!r}")


def vector_block(
    get: Callable[[str], Any], keys: list[str], n: int, where: str, what: str, finite: bool = True
) -> np.ndarray:
    """(n, D) float32: the datasets `keys` (each (n,) or (n, d)) side by side, in order.

    `get(key)` returns an array-like or raises KeyError. A missing key, a length other than `n` or
    a value that is not finite (unless `finite` is False: the caller checks per episode) is a
    SourceError naming `where` and the frame.
    """
    if not keys:
        return np.zeros((n, 0), np.float32)
    parts = []
    for key in keys:
        try:
            raw = np.asarray(get(key))
        except KeyError:
            raise SourceError(f"{where}: no {what} dataset {key!r}") from None
        if raw.dtype.kind not in "biuf":
            raise SourceError(f"{where}: {what} {key!r} holds {raw.dtype}, not numbers")
        if raw.ndim == 0 or len(raw) != n:
            got = "a scalar" if raw.ndim == 0 else f"{len(raw)} rows"
            raise SourceError(f"{where}: {what} {key!r} has {got}, the episode has {n} frames")
        parts.append(raw.reshape(n, -1).astype(np.float32))
    out = np.concatenate(parts, axis=1)
    bad = ~np.isfinite(out).all(axis=1)
    if finite and bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise SourceError(
            f"{where}: frame {k}: {what} ({', '.join(keys)}) is not finite ({out[k].tolist()}); "
            f"{int(bad.sum())} such frames"
        )
    return out


def check_images(shape: tuple[int, ...], dtype: np.dtype, key: str, where: str) -> tuple[int, int]:
    """(H, W) of an (n, H, W, 3) uint8 image dataset; a SourceError saying what it is otherwise."""
    if len(shape) != 4 or shape[-1] != 3 or np.dtype(dtype) != np.uint8:
        raise SourceError(
            f"{where}: {key!r} is {np.dtype(dtype)} {tuple(shape)}; expected uint8 RGB frames (n, H, W, 3)"
        )
    return int(shape[1]), int(shape[2])


def gt_ids(raw: np.ndarray, key: str, where: str) -> np.ndarray:
    """Instance segmentation (n, H, W) or (n, H, W, 1) as u8 GT ids (0 background)."""
    seg = np.asarray(raw)
    if seg.ndim == 4 and seg.shape[-1] == 1:
        seg = seg[..., 0]
    if seg.ndim != 3 or seg.dtype.kind not in "iu":
        raise SourceError(f"{where}: {key!r} is {seg.dtype} {seg.shape}; expected integer ids (n, H, W[, 1])")
    if seg.size and (seg.min() < 0 or seg.max() > 254):
        raise SourceError(
            f"{where}: {key!r} holds ids {int(seg.min())}..{int(seg.max())}; ground truth takes 0..254"
        )
    return seg.astype(np.uint8)
