"""flat_attn's training tokens on disk, read a minibatch at a time.

flat_attn's input is every training frame's patch tokens: 256 x 384 at 224 px, 192 KiB a frame in
the store's float16. Held as arrays (read whole as float32, copied for the demos a seed draws,
pickled to the fitting process and joined to the state there) they took 11.5 GB at 100 mw_hammer
demos, and 1,000 demos would not have fitted this machine's memory. Here they are written once per
evaluation, in the store's float16, to one .npy file that every fitting process maps read-only, so
the page cache holds one copy and a file larger than memory is read from disk instead of failing.
A seed's demos are a row index into it, and each training step gathers its minibatch as float32.
float16 -> float32 is exact, so a policy is fitted on the very values the arrays gave it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from pipeline.store.lock import holder_alive

WRITE_FRAMES = 256  # frames read from the store and written at a time: ~50 MB of float16 at 224 px
DIR_PREFIX = ".tokens-"


class TokenTable:
    """Rows `rows` of a (frames, tokens, dim) .npy file; pickles as its path and rows, not its data."""

    def __init__(self, path: Path, rows: np.ndarray | None = None) -> None:
        self.path = Path(path)
        self._map: np.ndarray | None = None
        n = len(self.tokens())
        self.rows = np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)
        if self.rows.size and (self.rows.min() < 0 or self.rows.max() >= n):
            raise IndexError(f"{self.path}: rows outside its {n} frames")

    @classmethod
    def write(
        cls,
        path: Path,
        n_frames: int,
        read: Callable[[int, int], np.ndarray],
        progress: Callable[[int], None],
    ) -> TokenTable:
        """Write frames [0, n_frames) as read(start, stop) gives them, WRITE_FRAMES at a time; the
        file takes the first block's dtype and frame shape."""
        out = None
        for start in range(0, n_frames, WRITE_FRAMES):
            block = np.asarray(read(start, min(n_frames, start + WRITE_FRAMES)))
            if out is None:
                out = np.lib.format.open_memmap(path, "w+", block.dtype, (n_frames, *block.shape[1:]))
            out[start : start + len(block)] = block
            progress(len(block))
        if out is None:
            raise ValueError(f"{path}: no frames to write")
        out.flush()
        del out
        return cls(path)

    def tokens(self) -> np.ndarray:
        if self._map is None:
            self._map = np.load(self.path, mmap_mode="r")
        return self._map

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.tokens().shape[1:])

    @property
    def width(self) -> int:
        return int(np.prod(self.frame_shape))

    def __len__(self) -> int:
        return len(self.rows)

    def select(self, rows: np.ndarray) -> TokenTable:
        """These rows of this table (no data is read)."""
        return TokenTable(self.path, self.rows[np.asarray(rows, np.int64)])

    def take(self, idx: np.ndarray) -> np.ndarray:
        """Rows idx of this table, flattened per frame, as float32."""
        return self.tokens()[self.rows[np.asarray(idx, np.int64)]].reshape(len(idx), -1).astype(np.float32)

    def __getstate__(self) -> dict:
        return {"path": self.path, "rows": self.rows}

    def __setstate__(self, state: dict) -> None:
        self.path, self.rows, self._map = state["path"], state["rows"], None


class TokenInputs:
    """A token set's policy input rows: the tokens, then the state when the protocol adds it (the
    column order of `bc.policy_input`). `train_policy` draws its minibatches through `take`."""

    def __init__(self, tokens: TokenTable, state: np.ndarray | None) -> None:
        if state is not None and len(state) != len(tokens):
            raise ValueError(f"{len(tokens)} token rows but {len(state)} state rows")
        self.tokens, self.state = tokens, state

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def width(self) -> int:
        return self.tokens.width + (0 if self.state is None else self.state.shape[1])

    def take(self, idx: np.ndarray) -> np.ndarray:
        x = self.tokens.take(idx)
        return x if self.state is None else np.concatenate([x, self.state[idx].astype(np.float32)], 1)


def dir_name(host: str, pid: int) -> str:
    """`.tokens-<host>-<pid>`: runs on several machines may share one output folder (`--first-seed`),
    and a pid alone is unique on one machine only."""
    return f"{DIR_PREFIX}{host}-{pid}"


def dir_owner(name: str) -> tuple[str, int] | None:
    """(host, pid) of a token dir's name; None for a name this module did not make."""
    host, _, pid = name.removeprefix(DIR_PREFIX).rpartition("-")
    return (host, int(pid)) if host and pid.isdigit() else None


def _owner_alive(path: Path, host: str, pid: int) -> bool:
    """Whether process `pid` on `host` that made `path` still runs (store.lock's test: another
    host's counts as alive). The dir's mtime stands for the owner's start, so a recycled pid, whose
    process started later, counts as gone."""
    try:
        started = path.stat().st_mtime
    except FileNotFoundError:  # removed meanwhile by another run
        return True
    return holder_alive({"pid": pid, "host": host, "started": started})


@contextlib.contextmanager
def token_dir(parent: Path, wanted: bool = True) -> Iterator[Path | None]:
    """A directory for this process's token files under `parent` (None when not `wanted`), removed
    afterwards. A killed run (kill -9) cannot remove its own; the next one on its machine removes
    those whose process is gone. Another machine's are never touched."""
    if not wanted:
        yield None
        return
    parent.mkdir(parents=True, exist_ok=True)
    me = (socket.gethostname(), os.getpid())
    for stale in parent.glob(f"{DIR_PREFIX}*"):
        owner = dir_owner(stale.name)
        if owner is not None and owner != me and not _owner_alive(stale, *owner):
            shutil.rmtree(stale, ignore_errors=True)
    path = parent / dir_name(*me)
    path.mkdir(exist_ok=True)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
