"""`make bench` stops at the first script that fails, so a stage whose inputs grew must not break the
slot benchmark's synthetic scene (it did once: describe began to read frames/image). This runs it at
the smallest size and checks it timed every row; the times themselves are not asserted."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_slot_benchmark_runs_every_stage_on_its_synthetic_scene() -> None:
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "bench_slots.py"),
            "--frames",
            "2",
            "--grid",
            "8",
            "--dim",
            "16",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [line.split()[0] for line in out.stdout.splitlines()[1:]]
    assert rows == ["describe", "bind.fit", "bind", "odin", "odin", "maskcut"]
    assert all(line.rstrip().endswith("ms/frame") for line in out.stdout.splitlines()[1:])
