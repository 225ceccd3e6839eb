"""One writer per store: a lock file naming its holder, replaced when the holder is dead."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import psutil


class LockError(RuntimeError):
    """Another live process holds the store."""


def holder_alive(info: dict) -> bool:
    """Whether the process `info` names (pid, host, start time) still runs; another host's counts as alive."""
    if info.get("host") != socket.gethostname():
        return True  # cannot check another machine: assume alive, the message names it
    pid = int(info.get("pid", -1))
    try:
        proc = psutil.Process(pid)
    except (psutil.NoSuchProcess, ValueError):
        return False
    # a recycled pid belongs to a process that started after the lock was taken
    return proc.create_time() <= float(info.get("started", 0)) + 1.0 and proc.status() != psutil.STATUS_ZOMBIE


def live_holder(path: Path) -> dict | None:
    """The holder info of the lock file at `path` when a live process holds it; None when there
    is no lock, a broken or half-written one, or one whose holder is gone."""
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        return None
    return info if info and holder_alive(info) else None


def held_since(info: dict) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("started", 0)))


class StoreLock:
    """Context manager: `with StoreLock(path): ...` holds `path` exclusively."""

    def __init__(self, path: Path, what: str):
        self.path = Path(path)
        self.what = what

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                info = live_holder(self.path)
                if info:
                    raise LockError(
                        f"{self.what} is in use by pid {info.get('pid')} on {info.get('host')} "
                        f"(started {held_since(info)}); wait for it to finish or stop it. Lock file: {self.path}"
                    ) from None
                self.path.unlink(missing_ok=True)  # stale: its holder is gone
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            return
        raise LockError(f"could not take the lock {self.path}")

    def release(self) -> None:
        try:
            info = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            return
        if info.get("pid") == os.getpid():
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> StoreLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
