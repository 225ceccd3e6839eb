"""Peak memory of a full pipeline run at N and 5N frames (goal: 5N peak <= 1.2x the N peak).

Each size runs `pipeline.engine.runner.run` on the first N frames of the built-in mw_hammer dataset, in a
fresh child process with a fresh store, every stage new. The peak resident set size is the child's
ru_maxrss (os.wait4), so nothing this process loaded counts. The baseline row is a child that only
imports the pipeline and loads the backbone: the memory that does not depend on frames.

    .venv/bin/python benchmarks/bench_memory.py [--frames 64] [--factor 5] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

BENCH_DIR = Path("data/bench/memory")

CHILD = r"""
import sys, time
sys.path.insert(0, "benchmarks")
from bench_pipeline import FirstFrames
from pipeline.engine.config import build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import run
from stages.attend import _load

n, store, dataset, *sets = sys.argv[1:]
config = build_config(dataset, list(all_stages()), sets)
_load(config.params("attend").backbone)
if int(n) > 0:
    source = FirstFrames(open_source(config.dataset, progress=False), int(n))
    t = time.perf_counter()
    run(config, store, source, progress=False, echo=lambda s: None)
    print(f"{time.perf_counter() - t:.1f}")
"""


def peak_rss(n: int, dataset: str, sets: list[str]) -> tuple[float, float]:
    """(peak RSS in MB, run seconds) of a child running the pipeline on the first `n` frames."""
    store = BENCH_DIR / f"{dataset}_{n}.zarr"
    for p in (store, store.with_name(store.name + ".soft")):
        shutil.rmtree(p, ignore_errors=True)
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(n), str(store), dataset, *sets],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    out = proc.stdout.read() if proc.stdout else ""
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"child for {n} frames failed (exit {proc.returncode})")
    seconds = float(out.strip().splitlines()[-1]) if n > 0 else 0.0
    return usage.ru_maxrss / 1024, seconds  # Linux: kilobytes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="mw_hammer")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--factor", type=int, default=5)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    t0 = time.perf_counter()
    base, _ = peak_rss(0, args.dataset, args.set)
    small, t_small = peak_rss(args.frames, args.dataset, args.set)
    big, t_big = peak_rss(args.frames * args.factor, args.dataset, args.set)
    print(f"peak RSS, {args.dataset}, full pipeline in a fresh child process (ru_maxrss):")
    print(f"  backbone loaded, no frames : {base:7.0f} MB")
    print(f"  {args.frames:4d} frames                : {small:7.0f} MB  ({t_small:.0f} s)")
    print(f"  {args.frames * args.factor:4d} frames                : {big:7.0f} MB  ({t_big:.0f} s)")
    print(
        f"  ratio {args.factor}x / 1x: {big / small:.2f} (goal <= 1.2); above the backbone: "
        f"{small - base:.0f} -> {big - base:.0f} MB"
    )
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
