"""Read a feature store for training: numpy episodes, a torch Dataset, or numpy batches (JAX).

    fs = FeatureStore("data/stores/mw_hammer.zarr")     # read-only, schema-validated
    fs.feature_sets()                                   # ['flat_cls', 'flat_pool', 'soft', 'attend/feats', ...]
    eps = fs.episodes("soft")                           # [Episode(features, action, state, ...)]
    ds = fs.torch_dataset("soft", history=4)            # items: {"feature", "action", "state", "history", ...}
    for batch in fs.batches("soft", batch_size=256):    # dicts of numpy arrays
        ...

Feature sets: "soft" = bind/vector, "flat_cls" = flat_cls/vector, "flat_pool" =
flat_pool/vector, any group with a `vector` array by its group name, and any
per-frame array by its full name ("describe/slots"). Only arrays whose stage is
*current* (root attrs `stages`, and the group's manifest fingerprint equal to
it) count as present: an array left on disk by a disabled, stale or failed
stage is not offered.

Concurrent writers (`soft features` on the same store). The writer only
touches `<store>.soft/building/` until it publishes, and publishes by swapping
whole group folders. The loader therefore:

- refuses to open a store whose lock is held by a live process
  (`StoreBusyError`, naming pid, host and start time) — what is published may
  be half way through a swap at that moment; a lock left by a dead process is
  ignored;
- pins the version of every group it reads when it opens (inode and mtime of
  the group's zarr.json: `Store.pin()`, pipeline/store/pins.py) and checks the
  pin before and after every read, in every worker. A writer that starts later
  may compute freely; as soon as it publishes a group being read, the read
  that overlapped the swap, and every later one, raises `StoreChangedError`
  instead of returning data that mixes two versions. Reopen the store to read the new version.

An Icechunk store (s3://, gs://, PATH.icechunk) needs none of that: the loader reads one snapshot,
main's tip when it opens or the one asked for (`FeatureStore(path, snapshot=ID)` or `tag=NAME`),
and later publishes never change what it sees (`fs.snapshot_id` says which one).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from pipeline.core.errors import ConfigError
from pipeline.store import Store, open_store
from pipeline.store.pins import Pins, StoreBusyError, StoreChangedError
from schemas import SPECS
from schemas.specs import FEATURE_SETS

# the two lock errors live with the store's pins (pipeline/store/pins.py); users import them from here
__all__ = ["Episode", "FeatureStore", "FrameDataset", "LoaderError", "StoreBusyError", "StoreChangedError"]

ACTION, STATE = "frames/action", "frames/state"
EPISODE_ARRAYS = ("episodes/index", "episodes/from", "episodes/to", "episodes/task")


class LoaderError(ConfigError):
    """The store cannot give what was asked (missing store, feature set, state...)."""


def resolve(feature: str) -> str:
    """Array name of a feature set name ("soft" -> "bind/vector", "odin" -> no vector: error later)."""
    if feature in FEATURE_SETS:
        return FEATURE_SETS[feature]
    if "/" not in feature and f"{feature}/vector" in SPECS:
        return f"{feature}/vector"
    return feature


@dataclass
class Episode:
    """One episode's arrays (axis 0 = frames)."""

    index: int  # episode id in the source
    task: str
    start: int  # first global frame in the store
    features: np.ndarray
    action: np.ndarray
    state: np.ndarray | None
    frame_index: np.ndarray


class _Reader:
    """Lazily opened zarr arrays with pin checks; picklable (reopens in each process).

    Arrays of at most `cache_bytes` are read whole on first use and kept: random
    access to single frames would otherwise decode a whole chunk per row. A
    forked process (a DataLoader worker) keeps the cache it inherited, the same
    data, so `preload` before the fork spares every worker the read, and lets
    workers forked from an Icechunk reader work at all (Icechunk's I/O threads
    do not survive fork()). The pins are still checked on every read (an
    Icechunk store has none: its snapshot is the pin).
    """

    def __init__(self, store: Store, names: Sequence[str], pins: Pins, cache_bytes: int = 0):
        self.store = store
        self.path = store.path
        self.names = tuple(dict.fromkeys(names))
        self.pins = pins.only(SPECS[n].group for n in self.names)
        self.cache_bytes = int(cache_bytes)
        self._arrays: dict[str, Any] | None = None
        self._cache: dict[str, np.ndarray] = {}
        self._pid = -1

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_arrays"], state["_cache"], state["_pid"] = None, {}, -1
        return state

    def _open(self) -> dict[str, Any]:
        if self._arrays is None or self._pid != os.getpid():
            self.check()
            root = self.store.root_group()
            self._arrays = {n: root[n] for n in self.names}
            self._pid = os.getpid()
        return self._arrays

    def preload(self) -> None:
        """Read every array that fits `cache_bytes` now, in this process."""
        for name in self.names:
            self._cached(name)

    def _cached(self, name: str) -> np.ndarray | None:
        if name in self._cache:
            return self._cache[name]
        a = self._open()[name]
        if a.nbytes > self.cache_bytes:
            return None
        self._cache[name] = np.asarray(a[...])
        return self._cache[name]

    def check(self) -> None:
        self.pins.check()

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._open()[name].shape)

    def slice(self, name: str, start: int, stop: int) -> np.ndarray:
        whole = self._cached(name)
        out = whole[start:stop].copy() if whole is not None else np.asarray(self._open()[name][start:stop])
        self.check()
        return out

    def gather(self, name: str, index: np.ndarray) -> np.ndarray:
        """Rows `index` (any shape, any order, repeats allowed): result shape index.shape + row."""
        whole = self._cached(name)
        if whole is not None:
            out = whole[np.asarray(index, dtype=np.int64)]
            self.check()
            return out
        arrays = self._open()
        flat = np.asarray(index, dtype=np.int64).ravel()
        uniq, inverse = np.unique(flat, return_inverse=True)
        if uniq.size and uniq[-1] - uniq[0] + 1 == uniq.size:
            rows = np.asarray(arrays[name][int(uniq[0]) : int(uniq[-1]) + 1])
        else:
            rows = np.asarray(arrays[name].get_orthogonal_selection((uniq,)))
        self.check()
        return rows[inverse].reshape(*np.shape(index), *rows.shape[1:])


class FeatureStore:
    """A feature store opened read-only for training."""

    def __init__(
        self,
        path: str | Path,
        *,
        cache_bytes: int = 64 << 20,
        snapshot: str | None = None,
        tag: str | None = None,
    ):
        """`cache_bytes`: arrays up to this size are held in memory (per process) once read.
        `snapshot` / `tag`: read that snapshot of an Icechunk store (default: main's tip now)."""
        self.cache_bytes = int(cache_bytes)
        self.store = open_store(path, snapshot=snapshot, tag=tag)
        self.path = self.store.path
        if not self.store.exists():
            raise LoaderError(f"{self.path}: no feature store there (run `soft features` to make one)")
        # the snapshot read from here on (None: a directory store, pinned group by group)
        self.snapshot_id: str | None = getattr(self.store, "snapshot_id", None)
        self.pins = self.store.pin()  # refused while a writer holds a directory store
        self.store.check_schema()
        self.attrs = self.store.attrs()
        self._present = self._present_arrays()
        missing = [n for n in (ACTION, *EPISODE_ARRAYS[:3], "frames/episode_index") if n not in self._present]
        if missing:
            raise LoaderError(
                f"{self.path}: the ingest stage is not current (missing {', '.join(missing)}); "
                f"run `soft features` on it"
            )
        self.pins.check()  # nothing was republished while the store's state was read
        ep = _Reader(self.store, EPISODE_ARRAYS, self.pins)
        n_ep = ep.shape("episodes/index")[0]
        self.episode_ids = ep.slice("episodes/index", 0, n_ep).astype(np.int64)
        self.episode_from = ep.slice("episodes/from", 0, n_ep).astype(np.int64)
        self.episode_to = ep.slice("episodes/to", 0, n_ep).astype(np.int64)
        self.tasks = [str(t) for t in ep.slice("episodes/task", 0, n_ep)]
        self.n_frames = int(self.episode_to[-1]) if n_ep else 0

    # ---- what is there --------------------------------------------------------------
    def _present_arrays(self) -> list[str]:
        current = self.store.current_stages() or set()
        return sorted(n for n in self.store.published_arrays() if n in SPECS and SPECS[n].stage in current)

    def present_arrays(self) -> list[str]:
        """Every array of a current stage."""
        return list(self._present)

    def feature_sets(self) -> list[str]:
        """Names accepted by `episodes`, `torch_dataset` and `batches`: aliases first, then per-frame arrays."""
        aliases = [a for a in sorted(FEATURE_SETS) if FEATURE_SETS[a] in self._present]
        groups = sorted(
            g
            for g in {n.split("/")[0] for n in self._present if n.endswith("/vector")}
            if g not in FEATURE_SETS and f"{g}/vector" not in FEATURE_SETS.values()
        )
        per_frame = [n for n in self._present if SPECS[n].per_frame]
        return aliases + groups + per_frame

    def array_name(self, feature: str) -> str:
        """The store array of a feature set; LoaderError listing the present ones when it is not there."""
        name = resolve(feature)
        if name in self._present and SPECS[name].per_frame:
            return name
        stage = SPECS[name].stage if name in SPECS else None
        st = (self.attrs.get("stages") or {}).get(stage or "", {})
        in_group = [n for n in self._present if n.startswith(name + "/") and SPECS[n].per_frame]
        if name not in SPECS and in_group:
            why = f"a group without a vector; name one of its arrays ({', '.join(in_group)})"
        elif name not in SPECS:
            why = "no such feature set or array"
        elif not SPECS[name].per_frame:
            why = "not a per-frame array"
        elif self.store.dropped_note(name):
            why = self.store.dropped_note(name)
        elif st.get("status") == "disabled":
            why = f"stage {stage} was disabled in the last run"
        elif self.store.has_node(SPECS[name].group):
            why = f"stage {stage} is not current (status {st.get('status', 'unknown')}); run `soft features`"
        else:
            why = f"stage {stage} has not written it"
        raise LoaderError(
            f"{self.path}: feature set {feature!r} ({name}) is not available: {why}. "
            f"Present: {', '.join(self.feature_sets()) or 'none'}"
        )

    def has_state(self) -> bool:
        return STATE in self._present and self._reader([STATE]).shape(STATE)[1] > 0

    def _reader(self, names: Sequence[str]) -> _Reader:
        return _Reader(self.store, names, self.pins, self.cache_bytes)

    def _names(self, feature: str, state: bool) -> tuple[str, list[str]]:
        name = self.array_name(feature)
        names = [name, ACTION]
        if state:
            if not self.has_state():
                raise LoaderError(f"{self.path}: {STATE} is absent or empty; pass state=False")
            names.append(STATE)
        return name, names

    def frames(self, episodes: Sequence[int] | None = None) -> np.ndarray:
        """Global frame indices of the chosen episode ids (all by default), in store order."""
        if episodes is None:
            return np.arange(self.n_frames, dtype=np.int64)
        pos = {int(e): i for i, e in enumerate(self.episode_ids)}
        bad = [int(e) for e in episodes if int(e) not in pos]
        if bad:
            raise LoaderError(
                f"{self.path}: episodes {bad} are not in the store; it has {self.episode_ids.tolist()}"
            )
        return np.concatenate(
            [np.arange(self.episode_from[pos[int(e)]], self.episode_to[pos[int(e)]]) for e in episodes]
            or [np.zeros(0, np.int64)]
        ).astype(np.int64)

    # ---- (a) numpy per episode --------------------------------------------------------
    def episodes(self, feature: str = "soft", *, state: bool | None = None) -> list[Episode]:
        """Every episode's feature rows, actions and states (state=None: when the store has them)."""
        state = self.has_state() if state is None else state
        name, names = self._names(feature, state)
        r = self._reader([*names, "frames/frame_index"])
        out = []
        for i, (a, b) in enumerate(zip(self.episode_from, self.episode_to)):
            a, b = int(a), int(b)
            out.append(
                Episode(
                    index=int(self.episode_ids[i]),
                    task=self.tasks[i],
                    start=a,
                    features=r.slice(name, a, b),
                    action=r.slice(ACTION, a, b),
                    state=r.slice(STATE, a, b) if state else None,
                    frame_index=r.slice("frames/frame_index", a, b),
                )
            )
        return out

    def rows(self, name: str, rows: np.ndarray) -> np.ndarray:
        """Rows `rows` of any published per-frame array (e.g. "ground_truth/masks"), pinned like
        every other read. Nothing is cached: a few rows never load a whole array."""
        reader = _Reader(self.store, [name], self.pins)
        return reader.gather(name, np.asarray(rows, dtype=np.int64))

    def array(self, feature: str) -> np.ndarray:
        """A whole feature array (all frames) in the store's dtype."""
        name = self.array_name(feature)
        return self._reader([name]).slice(name, 0, self.n_frames)

    # ---- (b) torch, (c) numpy batches -----------------------------------------------
    def torch_dataset(
        self,
        feature: str = "soft",
        *,
        history: int = 0,
        state: bool | None = None,
        episodes: Sequence[int] | None = None,
    ) -> FrameDataset:
        """A torch Dataset over frames (of `episodes`, default all); see FrameDataset. The arrays
        that fit `cache_bytes` are read here, so DataLoader workers forked later share them."""
        state = self.has_state() if state is None else state
        name, names = self._names(feature, state)
        reader = self._reader(names)
        reader.preload()
        return FrameDataset(reader, self._index(episodes), name, history, state)

    def batches(
        self,
        feature: str = "soft",
        *,
        batch_size: int = 256,
        history: int = 0,
        state: bool | None = None,
        episodes: Sequence[int] | None = None,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
    ) -> Iterator[dict[str, np.ndarray]]:
        """One pass over the frames in batches of numpy arrays (keys as FrameDataset items, batched)."""
        state = self.has_state() if state is None else state
        name, names = self._names(feature, state)
        index = self._index(episodes)
        reader = self._reader(names)
        order = (
            np.random.default_rng(seed).permutation(len(index.frames))
            if shuffle
            else np.arange(len(index.frames))
        )
        for s in range(0, len(order), batch_size):
            sel = order[s : s + batch_size]
            if drop_last and len(sel) < batch_size:
                break
            yield index.batch(reader, name, np.sort(sel) if not shuffle else sel, history, state)

    def _index(self, episodes: Sequence[int] | None) -> _FrameIndex:
        frames = self.frames(episodes)
        ep_pos = np.searchsorted(self.episode_to, frames, side="right")
        return _FrameIndex(frames, self.episode_from[ep_pos], self.episode_ids[ep_pos])


@dataclass
class _FrameIndex:
    frames: np.ndarray  # global frame of each item
    first: np.ndarray  # first global frame of the item's episode
    episode: np.ndarray  # episode id of each item

    def history_rows(self, items: np.ndarray, h: int) -> np.ndarray:
        """(n, h) global frames t-h..t-1 of each item, clipped to its episode's first frame."""
        t = self.frames[items][:, None]
        return np.maximum(t + np.arange(-h, 0)[None, :], self.first[items][:, None])

    def batch(
        self, reader: _Reader, name: str, items: np.ndarray, h: int, state: bool
    ) -> dict[str, np.ndarray]:
        t = self.frames[items]
        out = {
            "feature": reader.gather(name, t),
            "action": reader.gather(ACTION, t),
            "index": t,
            "episode": self.episode[items],
        }
        if state:
            out["state"] = reader.gather(STATE, t)
        if h:
            out["history"] = reader.gather(name, self.history_rows(items, h))
        return out


class FrameDataset(Dataset):
    """torch Dataset of frames. Item i is a dict of tensors:

    feature (row of the feature array), action, state (when asked), history (h
    rows: the features of frames t-h..t-1 of the same episode, oldest first;
    before the episode's first frame the first frame repeats), index (global
    frame), episode (episode id). Picklable: a spawned DataLoader worker opens
    the zarr arrays itself on first use; a forked one shares the arrays read
    when the dataset was made (those within `cache_bytes`). On an Icechunk
    store a forked worker can read nothing else: pass the DataLoader
    `multiprocessing_context="forkserver"` when the arrays exceed the cache.
    """

    def __init__(self, reader: _Reader, index: _FrameIndex, name: str, history: int, state: bool):
        if history < 0:
            raise LoaderError(f"history must be >= 0, got {history}")
        self.reader, self.index, self.name, self.history, self.state = (
            reader,
            index,
            name,
            int(history),
            state,
        )

    def __len__(self) -> int:
        return len(self.index.frames)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame item {i} out of range ({len(self)} items)")
        b = self.index.batch(self.reader, self.name, np.array([i % len(self)]), self.history, self.state)
        return {
            k: torch.from_numpy(np.ascontiguousarray(v[0])) if k not in ("index", "episode") else int(v[0])
            for k, v in b.items()
        }
