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
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil

CHILD = r"""
import json
import sys
from pathlib import Path
import numpy as np
from pipeline.consumers.loader import FeatureStore
from pipeline.eval.bc import PolicyFits, Protocol, episode_rows, store_data
from pipeline.eval.bc_policy import TrainSettings
from pipeline.eval.bc_tokens import token_dir

store, demos, steps, workers, scratch, *sets = sys.argv[1:]
fs = FeatureStore(Path(store))
demos = int(demos) or len(fs.episode_ids)
with token_dir(Path(scratch)) as tokens_dir:
    all_frames = store_data(fs, None, sets, tokens_dir)
    chosen = [int(e) for e in np.random.default_rng(0).permutation(fs.episode_ids)[:demos]]
    data = all_frames.select(episode_rows(fs, chosen))
    fits = PolicyFits(int(workers))
    protocol = Protocol(train=TrainSettings(steps=int(steps), checkpoints=1))
    try:
        for name, ckpts in fits.fit(sets, data, 0, protocol, 0):
            print(f"fitted {name}: loss {ckpts[-1].loss:.4f}", flush=True)
    finally:
        fits.close()
tokens, dim = data.shapes.get("flat_attn", (0, 0))
sizes = dict(frames=fs.n_frames, train=len(data.action), demos=demos, tokens=tokens, dim=dim)
print("sizes", json.dumps(sizes), flush=True)
"""


def private_and_resident(root: psutil.Process) -> tuple[int, int]:
    """(sum of private, sum of resident) bytes over `root` and its descendants; private is resident
    less the shared pages (mapped files, libraries): RssAnon."""
    anon = rss = 0
    for p in [root, *root.children(recursive=True)]:
        try:
            m = p.memory_info()
        except psutil.Error:
            continue  # ended between the listing and the read
        anon += m.rss - m.shared
        rss += m.rss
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
    print(
        f"{store}: every store frame's training data read, {args.steps} steps, {args.workers} fitting processes"
    )
    rows = [
        ("flat_cls beside blind (no tokens)", ["flat_cls", "blind"]),
        ("flat_attn beside flat_cls", ["flat_attn", "flat_cls"]),
    ]
    base = None
    for label, sets in rows:
        m = measure(store, sets, args, scratch)
        base = base if base is not None else m["anon"]
        print(f"{label}: {m['demos']} demos ({m['train']} of {m['frames']} frames); {m['losses']}")
        if m["tokens"]:
            print(f"  their flat_attn tokens ({m['tokens']} x {m['dim']}), float16 : {m['token_mb']:8.0f} MB")
        print(
            f"  peak private memory, all processes summed  : {m['anon'] / 2**20:8.0f} MB"
            + (f" (+{(m['anon'] - base) / 2**20:.0f} MB over the first row)" if m["tokens"] else "")
        )
        print(f"  peak resident memory (libraries, mapped files too): {m['rss'] / 2**20:8.0f} MB")
        print(f"  wall {m['wall']:.0f} s, CPU {m['cpu']:.0f} s (the child and its fitting processes)")


def measure(store: Path, sets: list[str], args: argparse.Namespace, scratch: Path) -> dict:
    """Peaks of one child's process tree while it reads the data and fits `sets`."""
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
            *sets,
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
    lines = out.splitlines()
    sizes = [json.loads(line.removeprefix("sizes ")) for line in lines if line.startswith("sizes ")]
    if len(sizes) != 1:
        raise SystemExit(f"the fitting child printed {len(sizes)} sizes lines, not one:\n{out}")
    n = sizes[0]
    return {
        "wall": time.perf_counter() - t0,
        "cpu": usage.ru_utime + usage.ru_stime,
        "anon": peak_anon,
        "rss": peak_rss,
        **n,
        "token_mb": n["train"] * n["tokens"] * n["dim"] * 2 / 2**20,
        "losses": ", ".join(line.removeprefix("fitted ") for line in lines if line.startswith("fitted ")),
    }


if __name__ == "__main__":
    main()
