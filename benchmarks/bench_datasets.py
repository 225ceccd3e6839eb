"""Generation time per built-in dataset (fresh output folders under a temp dir).

Usage: .venv/bin/python benchmarks/bench_datasets.py [--full]
Default sizes are small (quick check); --full uses the targets' sizes
(mw_hammer 10 demos <= 3 min, shapestacks_sim 1000 images <= 5 min on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pipeline.builtin import generate
from pipeline.builtin.writer import read_marker

QUICK = {
    "mw_hammer": {"episodes": 2},
    "shapestacks_sim": {"images": 100},
    "sim_pickupcup": {"episodes": 5},
    "mw_hammer_mcap": {"episodes": 2},
}
FULL = {
    "mw_hammer": {"episodes": 10},
    "shapestacks_sim": {"images": 1000},
    "sim_pickupcup": {"episodes": 100},
    "mw_hammer_mcap": {"episodes": 10},
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--only", nargs="*", help="dataset names")
    args = ap.parse_args()
    sizes = FULL if args.full else QUICK
    with tempfile.TemporaryDirectory() as tmp:
        for name, opts in sizes.items():
            if args.only and name not in args.only:
                continue
            t = time.perf_counter()
            root = generate(name, Path(tmp) / name, progress=False, **opts)
            wall = time.perf_counter() - t
            info = read_marker(root) or {}
            print(
                f"{name:16s} {opts}  wall {wall:6.1f} s  (simulate {info.get('seconds_simulate')} s, "
                f"write {info.get('seconds_write')} s)  frames {info.get('frames')}  "
                f"{1000 * wall / max(info.get('frames', 1), 1):.0f} ms/frame  "
                f"expert success {info.get('episodes')}/{info.get('attempts')}"
            )


if __name__ == "__main__":
    main()
