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


EPISODES_ACCEPTS = (
    "a number N (the first N episodes) or a list of episode ids (episodes=4,5 or episodes=[4,5])"
)


def episodes_spec(value: Any, where: str) -> int | tuple[int, ...] | None:
    """The `episodes` option of a source checked for form: None (all), N or episode ids. Sources check
    it when made, so a wrong type fails before a store is touched, as one line."""
    if value is None:
        return None
    if _is_int(value):
        if value < 1:
            raise SourceError(f"{where}: episodes={value}: takes {EPISODES_ACCEPTS}; N must be >= 1")
        return int(value)
    if isinstance(value, (list, tuple)) and value and all(_is_int(e) for e in value):
        ids = tuple(int(e) for e in value)
        dup = sorted({e for e in ids if ids.count(e) > 1})
        if dup:
            raise SourceError(f"{where}: episodes={list(ids)} names episodes {dup} more than once")
        return ids
    raise SourceError(f"{where}: episodes takes {EPISODES_ACCEPTS}, got {value!r}")


def select_episodes(spec: Any, available_ids: list[int] | tuple[int, ...], where: str) -> list[int]:
    """The episode ids that `episodes = spec` selects from `available_ids` (the source's order): all for
    None, the first N for N, the given ids in the given order for a list. Every source reads the
    option through this, so `--set episodes=...` means the same for each."""
    spec = episodes_spec(spec, where)
    ids = [int(e) for e in available_ids]
    if spec is None:
        return ids
    if isinstance(spec, int):
        if spec > len(ids):
            raise SourceError(
                f"{where}: episodes={spec} asks for the first {spec} episodes; it has {len(ids)}"
            )
        return ids[:spec]
    have = set(ids)
    missing = [e for e in spec if e not in have]
    if missing:
        raise SourceError(
            f"{where}: episodes {missing} do not exist; the dataset has episodes "
            f"{min(ids, default=0)}..{max(ids, default=-1)} ({len(ids)} in all)"
        )
    return list(spec)


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
