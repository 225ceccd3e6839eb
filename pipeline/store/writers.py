"""Several writers on one Icechunk store: who wrote a commit, and what main's commits since a
build began changed.

Object storage has no lock file, so two `soft features` runs may build at once. Each commit names
its writer (host, pid, command); a build's publish checks main's commits since the build forked:
when none touched the build's groups or the groups it read, the build is replayed onto main's tip
(rebased); otherwise the publish is refused with the other writer's name.
"""

from __future__ import annotations

import datetime
import os
import socket
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import icechunk
import psutil

from pipeline.store import StoreError

# a build branch of another fingerprint, last written this long ago by a writer we cannot check, is
# abandoned: a live build commits at least every COMMIT_SECONDS (300 s) while chunks finish
ABANDONED_AFTER = datetime.timedelta(hours=2)


class StoreConflictError(StoreError):
    """Another writer changed what this run built or read while it built a stage."""


def _started() -> float:
    try:
        return psutil.Process().create_time()
    except psutil.Error:
        return 0.0


WRITER = {
    "host": socket.gethostname(),
    "pid": os.getpid(),
    "started": _started(),
    "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:200],
}
_PID = os.getpid()


def writer() -> dict[str, Any]:
    """This process as a commit's metadata names it (re-read after a fork: the pid changes)."""
    global _PID
    if os.getpid() != _PID:
        _PID = os.getpid()
        WRITER.update(pid=_PID, started=_started())
    return dict(WRITER)


def describe(meta: dict[str, Any]) -> str:
    """'pid 4121 on host-a (soft features --dataset x), 2026-12-21T20:41:07+0000' for a commit's metadata."""
    w = meta.get("writer") or {}
    who = f"pid {w.get('pid', '?')} on {w.get('host', '?')}" if w else "a writer that did not name itself"
    command = f" ({w['command']})" if w.get("command") else ""
    return f"{who}{command}, {meta.get('time', 'at an unknown time')}"


def is_mine(meta: dict[str, Any]) -> bool:
    w = meta.get("writer") or {}
    me = writer()
    return (w.get("host"), w.get("pid"), w.get("started")) == (me["host"], me["pid"], me["started"])


def is_dead(meta: dict[str, Any]) -> bool:
    """Whether the commit's writer is known to be gone (it ran on this host and its process ended)."""
    w = meta.get("writer") or {}
    if w.get("host") != socket.gethostname():
        return False
    try:
        proc = psutil.Process(int(w.get("pid", -1)))
    except (psutil.NoSuchProcess, ValueError):
        return True
    # a recycled pid belongs to a process that started later
    return proc.create_time() > float(w.get("started", 0)) + 1.0 or proc.status() == psutil.STATUS_ZOMBIE


def abandoned(snapshot: icechunk.SnapshotInfo, now: datetime.datetime | None = None) -> bool:
    """A build branch whose last commit's writer is gone, or that nothing wrote for ABANDONED_AFTER."""
    meta = dict(snapshot.metadata)
    if is_mine(meta) or is_dead(meta):
        return True
    now = now or datetime.datetime.now(datetime.UTC)
    return now - snapshot.written_at > ABANDONED_AFTER


def touched(meta: dict[str, Any]) -> set[str] | None:
    """The top-level groups a commit on main changed; None when its kind does not say (assume all)."""
    kind = meta.get("kind")
    if kind == "publish":
        return set(meta.get("groups") or ())
    if kind == "retention":
        return {str(a).split("/", 1)[0] for a in meta.get("arrays") or ()}
    if kind == "run":
        return set()  # the root attributes only
    if kind in ("begin", "prepare", "chunks"):
        return set()  # a build's own commits: on main only under its publish, which names its groups
    return None


@dataclass(frozen=True)
class Change:
    """One commit on main since a build forked from it."""

    snapshot: str
    meta: dict[str, Any]

    @property
    def groups(self) -> set[str] | None:
        return touched(self.meta)


def changes_since(repo: icechunk.Repository, base: str, branch: str = "main") -> list[Change] | None:
    """main's commits after `base`, oldest first; None when `base` is not in main's history (main
    was reset past it)."""
    out: list[Change] = []
    for s in repo.ancestry(branch=branch):
        if s.id == base:
            return out[::-1]
        out.append(Change(s.id, dict(s.metadata)))
    return None


def first_overlap(changes: Iterable[Change], groups: Iterable[str]) -> tuple[Change, set[str]] | None:
    """The first change that touched any of `groups` (or that cannot say what it touched), with
    the groups in common."""
    wanted = set(groups)
    for c in changes:
        g = c.groups
        if g is None:
            return c, wanted
        if g & wanted:
            return c, g & wanted
    return None


def overlap_message(location: str, stage: str, change: Change, common: set[str], built: set[str]) -> str:
    """Why a build cannot be published onto main: which commit, by whom, touched which group."""
    what = change.meta.get("kind") or "an unnamed change"
    if change.meta.get("stage"):
        what = f"{what} of {change.meta['stage']}"
    role = "wrote" if common & built else "read"
    return (
        f"store {location}: while {stage} was built, {describe(change.meta)} committed {what} "
        f"(snapshot {change.snapshot[:12]}), which changed {', '.join(sorted(common))} that {stage} {role}; "
        f"this run's build is not published. Run `soft features` again once that run has finished: "
        f"it plans against the new main"
    )


def merged_stages(ours: dict[str, Any], main: dict[str, Any], mine: Iterable[str]) -> dict[str, Any]:
    """The root attributes' `stages` after a rebased publish: main's entries (newer than this run's
    view) for every stage, this run's for the stages it published."""
    out = {**(ours or {}), **(main or {})}
    for name in mine:
        if name in (ours or {}):
            out[name] = ours[name]
    return out
