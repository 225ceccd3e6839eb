"""What the store engine costs: the full pipeline into a zarr directory, a local Icechunk store and
an Icechunk store on an S3 server (moto's, on 127.0.0.1).

Each engine runs `pipeline.engine.runner.run` twice, on the first N and the first 3N frames
(default 32 and 96) of the built-in mw_hammer dataset, each into a fresh store, every stage new,
on the threads scheduler with run.workers=2. It reports wall and CPU seconds of both runs (CPU:
this process, the S3 server's threads included), the marginal rate 2N / (t(3N) - t(N)), the
commits the Icechunk engine made and the bytes the store holds. On a shared machine wall times
swing with load; compare the CPU columns.

    .venv/bin/python benchmarks/bench_stores.py [--frames 32] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from bench_pipeline import FirstFrames, table
from bench_schedulers import cpu_seconds

from pipeline.engine.config import build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import run

BENCH_DIR = Path("data/bench/stores")
BUCKET = "soft-bench"


@contextlib.contextmanager
def s3_server() -> Iterator[None]:
    """moto's S3 server on a free port, with the standard AWS variables pointing at it."""
    import boto3
    from moto.server import ThreadedMotoServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ALLOW_HTTP": "1",
        "AWS_ACCESS_KEY_ID": "bench",
        "AWS_SECRET_ACCESS_KEY": "bench",
        "AWS_REGION": "us-east-1",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket=BUCKET)
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def stored_objects(location: str) -> list[tuple[str, int]]:
    """(key relative to the store, bytes) of every object or file a store holds."""
    if location.startswith("s3://"):
        import boto3

        s3 = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"], region_name="us-east-1")
        prefix = location.split("/", 3)[3]
        pages = s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix)
        return [
            (o["Key"][len(prefix) :].lstrip("/"), o["Size"]) for p in pages for o in p.get("Contents", [])
        ]
    root = Path(location)
    return [(str(f.relative_to(root)), f.stat().st_size) for f in root.rglob("*") if f.is_file()]


def stored_bytes(location: str) -> int:
    return sum(size for _, size in stored_objects(location))


def commits(location: str) -> str:
    from pipeline.store import is_versioned
    from pipeline.store.versioned import VersionedStore

    if not is_versioned(location):
        return "-"
    return str(len(VersionedStore(location).log()))  # main reaches every batch commit


def fresh(location: str) -> None:
    if "://" not in location:
        for p in (Path(location), Path(location + ".soft")):
            shutil.rmtree(p, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="mw_hammer")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    from stages.attend import _load

    sets = ["ingest.size=224", "run.workers=2", *args.set]
    config = build_config(args.dataset, list(all_stages()), sets)
    _load(config.params("attend").backbone)  # the backbone's first load is no engine's cost
    rows = [
        (
            "store",
            f"wall s {args.frames} / {3 * args.frames}",
            f"CPU s {args.frames} / {3 * args.frames}",
            "marginal frames/s",
            "marginal CPU ms/frame",
            f"commits ({3 * args.frames})",
            f"MB ({3 * args.frames})",
        )
    ]
    with s3_server():
        for name in ("zarr directory", "Icechunk, local disk", "Icechunk, S3 (moto)"):
            measured = []
            for n_frames in (args.frames, 3 * args.frames):
                location = {
                    "zarr directory": str(BENCH_DIR / f"{args.dataset}_{n_frames}.zarr"),
                    "Icechunk, local disk": str(BENCH_DIR / f"{args.dataset}_{n_frames}.icechunk"),
                    "Icechunk, S3 (moto)": f"s3://{BUCKET}/{args.dataset}_{n_frames}_{time.time_ns()}",
                }[name]
                fresh(location)
                source = FirstFrames(open_source(config.dataset, progress=False), n_frames)
                store = location if "://" in location else Path(location)
                cpu, t = cpu_seconds(), time.perf_counter()
                run(config, store, source, progress=False, echo=lambda s: None)
                measured.append((source.scan().n_frames, time.perf_counter() - t, cpu_seconds() - cpu))
            (n1, w1, c1), (n3, w3, c3) = measured
            rows.append(
                (
                    name,
                    f"{w1:.1f} / {w3:.1f}",
                    f"{c1:.1f} / {c3:.1f}",
                    f"{(n3 - n1) / (w3 - w1):.2f}",
                    f"{1000 * (c3 - c1) / (n3 - n1):.0f}",
                    commits(location),
                    f"{stored_bytes(location) / 1e6:.1f}",
                )
            )
            print(table(rows[:1] + rows[-1:]).splitlines()[-1], flush=True)
    print(
        f"bench_stores: {args.dataset}, {args.frames} and {3 * args.frames} frames, threads scheduler, "
        f"2 workers, {len(os.sched_getaffinity(0))} cores, load avg {os.getloadavg()[0]:.1f}"
    )
    print(table(rows))


if __name__ == "__main__":
    main()
