"""What every demonstration source gives the `ingest` stage.

A source owns all file I/O of a dataset: it scans the files once (episode
lengths, shapes, problems) and then reads any range of global frames. Frames
are numbered 0..F-1 over the kept episodes in order.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np


class SourceError(ValueError):
    """Bad input: the message names the file, topic or episode and the frame."""


@dataclass(frozen=True)
class EpisodeInfo:
    index: int  # episode id as the source names it
    length: int  # frames kept
    task: str = ""


@dataclass(frozen=True)
class SourceIndex:
    """Result of a scan: what the store's frames/ and episodes/ will hold."""

    episodes: tuple[EpisodeInfo, ...]
    fps: float
    image_shape: tuple[int, int, int]  # (H, W, 3) as stored in the source
    action_dim: int
    state_dim: int
    has_ground_truth: bool = False
    ground_truth_names: dict[int, str] = field(default_factory=dict)
    skipped: tuple[str, ...] = ()  # human-readable: what --on-error skip left out, and why
    dropped_frames: int = 0  # e.g. MCAP frames with no action/state within tolerance

    @property
    def n_frames(self) -> int:
        return sum(e.length for e in self.episodes)

    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lengths = np.array([e.length for e in self.episodes], dtype=np.int64)
        to = np.cumsum(lengths)
        return to - lengths, to


def empty_frames(index: SourceIndex) -> dict[str, np.ndarray]:
    """What `read` returns for an empty range: every array with zero frames."""
    h, w, _ = index.image_shape
    out = {
        "image": np.zeros((0, h, w, 3), np.uint8),
        "episode_index": np.zeros(0, np.int64),
        "frame_index": np.zeros(0, np.int64),
        "timestamp": np.zeros(0, np.float64),
        "action": np.zeros((0, index.action_dim), np.float32),
        "state": np.zeros((0, index.state_dim), np.float32),
    }
    if index.has_ground_truth:
        out["gt_masks"] = np.zeros((0, h, w), np.uint8)
    return out


def read_by_episode(
    index: SourceIndex, start: int, stop: int, segment: Callable[[int, int, int], dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    """Global frames [start, stop) as the concatenation of `segment(i, a, b)`: frames a..b-1 of the
    i-th kept episode. Every source's `read` is this loop around its own episode reader."""
    if not (0 <= start <= stop <= index.n_frames):
        raise IndexError(f"frames [{start}, {stop}) outside 0..{index.n_frames}")
    lo_b, hi_b = index.episode_bounds()
    parts: dict[str, list[np.ndarray]] = {}
    for i in range(len(index.episodes)):
        a, b = max(start, int(lo_b[i])), min(stop, int(hi_b[i]))
        if a >= b:
            continue
        for k, v in segment(i, a - int(lo_b[i]), b - int(lo_b[i])).items():
            parts.setdefault(k, []).append(v)
    if not parts:
        return empty_frames(index)
    return {k: np.concatenate(v) for k, v in parts.items()}


class OpenFilesPerThread:
    """Mixin for sources that keep open files (decoders, readers) per thread in `self._local`.

    Dask pickles a source to send it to worker processes; open files must not travel, so
    pickling drops them and each unpickled copy opens its own lazily.
    """

    _local: threading.local

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_local", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    def _open_cached(self, path: Path, opener: Callable[[Path], Any], limit: int) -> Any:
        """This thread's open handle for `path` (opened with `opener`), keeping at most `limit`
        open: the least recently used one is closed."""
        cache: OrderedDict | None = getattr(self._local, "open_files", None)
        if cache is None:
            cache = self._local.open_files = OrderedDict()
        handle = cache.get(path)
        if handle is None:
            handle = cache[path] = opener(path)
            while len(cache) > limit:
                cache.popitem(last=False)[1].close()
        cache.move_to_end(path)
        return handle

    def _close_cached(self, path: Path) -> None:
        cache = getattr(self._local, "open_files", None)
        if cache and path in cache:
            cache.pop(path).close()


class Source(Protocol):
    """A demonstration source. `read` is called from Dask workers, possibly in
    other processes, so a source must be picklable and open files lazily."""

    def describe(self) -> dict:
        """JSON-able description (kind, path, keys, options, file signatures) for the fingerprint."""
        ...

    def scan(self) -> SourceIndex:
        """Validate the files and index episodes; raise SourceError on bad input
        (or, when the source was made with on_error="skip", leave the bad
        episodes out and list them in `SourceIndex.skipped`)."""
        ...

    def read(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Global frames [start, stop): ``image`` (n,H,W,3) u8, ``episode_index``,
        ``frame_index`` (n,) i64, ``timestamp`` (n,) f64, ``action`` (n,A) f32,
        ``state`` (n,S) f32, and ``gt_masks`` (n,H,W) u8 when the source has
        ground truth. Raises SourceError naming file/episode/frame."""
        ...
