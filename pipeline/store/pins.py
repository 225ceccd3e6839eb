"""A reader's pin on a directory store: the version of each group it read, so that a publish after
it opened is an error rather than a silent mix of two versions.

A directory store publishes by swapping group folders, one group at a time (docs/architecture.md).
A reader therefore records, when it opens, each group's `zarr.json` identity (inode and mtime, which
a swap changes), and checks them after every read. An Icechunk store needs none of this: its reader
reads one snapshot, which later publishes never change, so its pin is empty.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.store.lock import LockError, held_since, live_holder


class StoreBusyError(LockError):
    """A live `soft features` holds the store's lock."""


class StoreChangedError(LockError):
    """A writer published a new version of a group after the reader pinned it."""


def lock_holder(work: Path | None) -> dict | None:
    """The lock's holder info when a live process holds the store whose work folder is `work`."""
    return None if work is None else live_holder(work / "lock")


def busy_message(path: Path | str, work: Path, info: dict) -> str:
    return (
        f"store {path} is being written by pid {info.get('pid')} on {info.get('host')} "
        f"(started {held_since(info)}); wait for `soft features` to finish, then open it again. "
        f"Lock file: {work / 'lock'}"
    )


def _identities(path: Path, groups: Iterable[str]) -> dict[str, tuple[int, int]]:
    out = {}
    for g in groups:
        try:
            st = os.stat(path / g / "zarr.json")
        except FileNotFoundError:
            continue
        out[g] = (st.st_ino, st.st_mtime_ns)
    return out


@dataclass(frozen=True)
class Pins:
    """The groups a reader pinned and their identities; empty for a snapshot. Picklable, so a
    DataLoader worker checks the same pins."""

    path: Path | str
    work: Path | None = None
    groups: dict[str, tuple[int, int]] = field(default_factory=dict)

    def only(self, groups: Iterable[str]) -> Pins:
        """These pins narrowed to `groups` (the ones an array reader reads)."""
        keep = set(groups)
        return Pins(self.path, self.work, {g: v for g, v in self.groups.items() if g in keep})

    def check(self) -> None:
        """Raise StoreChangedError, naming the writer where it can, when a pinned group was
        republished; one stat per group when nothing changed."""
        if not self.groups:
            return
        now = _identities(Path(self.path), self.groups)
        changed = sorted(g for g, v in self.groups.items() if now.get(g) != v)
        if changed:
            holder = lock_holder(self.work)
            who = f" by pid {holder.get('pid')} on {holder.get('host')}" if holder else ""
            raise StoreChangedError(
                f"store {self.path}: group(s) {', '.join(changed)} were republished{who} after the loader "
                f"opened it; reopen the store (FeatureStore) to read the new version"
            )


def _refuse_if_busy(path: Path, work: Path) -> None:
    holder = lock_holder(work)
    if holder:
        raise StoreBusyError(busy_message(path, work, holder))


def pin_groups(path: Path, work: Path) -> Pins:
    """Pin every group of a directory store; refused (StoreBusyError) while a live writer holds its
    lock."""
    _refuse_if_busy(path, work)
    groups = sorted(d.name for d in path.iterdir() if (d / "zarr.json").is_file()) if path.is_dir() else []
    pins = Pins(path, work, _identities(path, groups))
    _refuse_if_busy(path, work)  # a writer that took the lock meanwhile may be swapping groups
    return pins
