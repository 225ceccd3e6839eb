"""Memory of eval-bc's policy fits with flat_attn's patch tokens (pipeline/eval/bc_tokens.py).

A child process does what eval-bc does before its rollouts: reads a store's training data (flat_attn's
tokens and flat_cls's vectors), draws a seed's demos, and fits both policies side by side in
`--workers` processes. This process samples the child's process tree every 0.1 s and reports the
peak of its summed private (anonymous) memory and of its summed resident memory. Resident memory
counts the token file's pages that each fitting process maps; they are the page cache's, shared
and reclaimable, so the private peak is the one that decides whether a run fits the machine.

    .venv/bin/python benchmarks/bench_bc_memory.py [--store S] [--demos N] [--steps 200] [--set K=V ...]

Without --store it brings data/stores/<dataset>.zarr up to date at retention all, as eval-bc with
flat_attn does (a fresh machine runs the pipeline once).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil

CHILD = r"""
import sys
from pathlib import Path
import numpy as np
from pipeline.consumers.loader import FeatureStore
from pipeline.eval.bc import PolicyFits, Protocol, episode_rows, store_data
from pipeline.eval.bc_policy import TrainSettings
from pipeline.eval.bc_tokens import token_dir

store, demos, steps, workers, scratch = sys.argv[1:]
fs = FeatureStore(Path(store))
demos = int(demos) or len(fs.episode_ids)
with token_dir(Path(scratch)) as tokens_dir:
    all_frames = store_data(fs, None, ["flat_attn", "flat_cls"], tokens_dir)
    chosen = [int(e) for e in np.random.default_rng(0).permutation(fs.episode_ids)[:demos]]
    data = all_frames.select(episode_rows(fs, chosen))
    fits = PolicyFits(int(workers))
    protocol = Protocol(train=TrainSettings(steps=int(steps), checkpoints=1))
    try:
        for name, ckpts in fits.fit(["flat_attn", "flat_cls"], data, 0, protocol, 0):
            print(f"fitted {name}: loss {ckpts[-1].loss:.4f}", flush=True)
    finally:
        fits.close()
print(f"frames {fs.n_frames} {len(data.action)} {demos}", *data.shapes["flat_attn"])
"""


def private_and_resident(root: psutil.Process) -> tuple[int, int]:
    """(sum of RssAnon, sum of RSS) in bytes over `root` and its descendants."""
    anon = rss = 0
    for p in [root, *root.children(recursive=True)]:
        try:
            fields = dict(
                line.split(":", 1) for line in Path(f"/proc/{p.pid}/status").read_text().splitlines()
            )
        except (OSError, psutil.Error):
            continue  # ended between the listing and the read
        anon += int(fields.get("RssAnon", "0 kB").split()[0]) * 1024
        rss += int(fields.get("VmRSS", "0 kB").split()[0]) * 1024
    return anon, rss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="mw_hammer")
    ap.add_argument("--store", type=Path, help="a store at retention all (default: brought up to date)")
    ap.add_argument("--demos", type=int, default=0, help="demos to fit on (default: every episode)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    store = args.store
    if store is None:
        from pipeline.engine.config import build_config
        from pipeline.engine.registry import all_stages
        from pipeline.eval.common import up_to_date_store

        config = build_config(args.dataset, list(all_stages()), args.set)
        store = up_to_date_store(config, None, progress=True, echo=print, retention="all")
    scratch = Path("data/bench/bc_memory")
    scratch.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CHILD,
            str(store),
            str(args.demos),
            str(args.steps),
            str(args.workers),
            str(scratch),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    root = psutil.Process(child.pid)
    peak_anon = peak_rss = 0
    while True:
        anon, rss = private_and_resident(root)
        peak_anon, peak_rss = max(peak_anon, anon), max(peak_rss, rss)
        pid, status, usage = os.wait4(child.pid, os.WNOHANG)  # usage: the child and its waited workers
        if pid:
            break
        time.sleep(0.1)
    out = child.stdout.read() if child.stdout else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"the fitting child failed (exit {os.waitstatus_to_exitcode(status)}):\n{out}")
    wall = time.perf_counter() - t0
    cpu = usage.ru_utime + usage.ru_stime
    frames, train_frames, demos, tokens, dim = (int(v) for v in out.split("frames", 1)[1].split())
    token_mb = train_frames * tokens * dim * 2 / 2**20
    print(out.split("frames", 1)[0].rstrip())
    print(f"{store}: {frames} frames; fitted on {demos} demos ({train_frames} frames), {args.steps} steps")
    print(f"  their flat_attn tokens ({tokens} x {dim}), float16 : {token_mb:8.0f} MB")
    print(f"  peak private memory, all processes summed  : {peak_anon / 2**20:8.0f} MB")
    print(f"  peak resident memory (with mapped tokens)  : {peak_rss / 2**20:8.0f} MB")
    print(f"  wall {wall:.0f} s, CPU {cpu:.0f} s (the child and its fitting processes)")


if __name__ == "__main__":
    main()
