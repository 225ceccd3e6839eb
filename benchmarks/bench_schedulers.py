"""Which scheduler layout to use on this machine: the full pipeline under several Dask layouts.

Each layout runs `pipeline.engine.runner.run` twice, on the first N and on the first 3N frames
(default 64 and 192) of the built-in mw_hammer dataset, each into a fresh store, every stage
new, CRF on. It reports wall seconds and CPU seconds (this process and its finished children,
the worker processes of a LocalCluster) of both runs, and the marginal rate
2N / (t(3N) - t(N)): the frames/s a long run settles at once the cluster has started and
every worker process has loaded the backbone. Layouts (workers x threads, attend's torch
threads):

- the threads scheduler with run.workers = 1 and 2;
- --scheduler distributed, a LocalCluster of run.workers processes x run.threads_per_worker
  threads: 1x2, 2x1, and 2x1 with attend.threads=1.

    .venv/bin/python benchmarks/bench_schedulers.py [--frames 64] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import shutil
import time
from pathlib import Path

from bench_pipeline import FirstFrames, table

from pipeline.engine.config import build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import run

BENCH_DIR = Path("data/bench/schedulers")

LAYOUTS = [
    ("threads", 1, 1, 0),
    ("threads", 2, 1, 0),
    ("distributed", 1, 2, 0),
    ("distributed", 2, 1, 0),
    ("distributed", 2, 1, 1),
]


def cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="mw_hammer")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    import distributed  # noqa: F401  (it configures its loggers on import; quiet them after)

    logging.getLogger("distributed").setLevel(logging.WARNING)
    from stages.attend import _load

    base = ["ingest.size=224", *args.set]
    _load(build_config(args.dataset, list(all_stages()), base).params("attend").backbone)
    rows = [
        (
            "scheduler",
            "workers x threads",
            "attend threads",
            f"wall s {args.frames} / {3 * args.frames}",
            f"CPU s {args.frames} / {3 * args.frames}",
            "marginal frames/s",
            "marginal CPU ms/frame",
        )
    ]
    for scheduler, workers, threads, attend_threads in LAYOUTS:
        sets = [*base, f"run.workers={workers}", f"run.threads_per_worker={threads}"]
        sets += [f"attend.threads={attend_threads}"] if attend_threads else []
        config = build_config(args.dataset, list(all_stages()), sets)
        measured = []
        for n_frames in (args.frames, 3 * args.frames):
            source = FirstFrames(open_source(config.dataset, progress=False), n_frames)
            store = BENCH_DIR / f"{args.dataset}_{n_frames}.zarr"
            for p in (store, store.with_name(store.name + ".soft")):
                shutil.rmtree(p, ignore_errors=True)
            cpu, t = cpu_seconds(), time.perf_counter()
            run(config, store, source, progress=False, echo=lambda s: None, scheduler=scheduler)
            measured.append((source.scan().n_frames, time.perf_counter() - t, cpu_seconds() - cpu))
        (n1, w1, c1), (n3, w3, c3) = measured
        layout = f"{workers} x {threads}" if scheduler == "distributed" else f"{workers} threads"
        rows.append(
            (
                scheduler,
                layout,
                str(attend_threads or "all"),
                f"{w1:.1f} / {w3:.1f}",
                f"{c1:.1f} / {c3:.1f}",
                f"{(n3 - n1) / (w3 - w1):.2f}",
                f"{1000 * (c3 - c1) / (n3 - n1):.0f}",
            )
        )
        print(table(rows[:1] + rows[-1:]).splitlines()[-1], flush=True)
    print(
        f"bench_schedulers: {args.dataset}, {args.frames} and {3 * args.frames} frames, "
        f"{len(os.sched_getaffinity(0))} cores, "
        f"load avg {os.getloadavg()[0]:.1f}"
    )
    print(table(rows))


if __name__ == "__main__":
    main()
