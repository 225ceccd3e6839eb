from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from pipeline.store.lock import LockError, StoreLock


def test_second_holder_refused_with_holder_named(tmp_path):
    path = tmp_path / "lock"
    with StoreLock(path, "store X"):
        with pytest.raises(LockError) as e:
            StoreLock(path, "store X").acquire()
        msg = str(e.value)
        assert f"pid {os.getpid()}" in msg and socket.gethostname() in msg and "started" in msg
    assert not path.exists()


def test_stale_lock_of_dead_process_is_replaced(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    dead_pid = int(proc.stdout)
    path = tmp_path / "lock"
    path.write_text(json.dumps({"pid": dead_pid, "host": socket.gethostname(), "started": time.time() - 5}))
    with StoreLock(path, "store X"):
        assert json.loads(path.read_text())["pid"] == os.getpid()


def test_lock_of_recycled_pid_is_stale(tmp_path):
    # our own pid, but "taken" long before this process started: a recycled pid
    path = tmp_path / "lock"
    path.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": 1000.0}))
    with StoreLock(path, "store X"):
        assert json.loads(path.read_text())["started"] > 1000.0
