"""How chunk size and commit batch size drive an Icechunk store's cost: write throughput, seconds
per commit, and the metadata (manifests, snapshots, transaction logs) a store carries per chunk.

Issue 24 asks what a 240M-frame store needs. Those numbers follow from three measured rates: bytes
of metadata per chunk reference, seconds per commit, and data throughput per chunk size. This
benchmark measures them on a local Icechunk store and on moto's S3 server (127.0.0.1; a real
bucket adds network latency per request, which larger chunks and batches amortise further), with
arrays shaped like a compact store's per-frame outputs:

- `bind/vector`, `bind/vector_geom` (float16, 2,432 values a frame, 4.8 KB each);
- `refine/masks` at 64×64 (uint8, 4 KB a frame);
- `frames/image` as stored: 16 KB a frame, what zstd made of mw_hammer's 224×224 renders
  (docs/store.md), written here as 16,384 random bytes a frame.

Data is random (incompressible), so bytes written are the raw sizes. Metadata is counted after
the arrays' creating commit, so the per-reference figure is the marginal cost of one more chunk. Each configuration writes
`--frames` frames in chunks of `chunk_frames`, commits every `commit_every` chunks (as the runner's
BuildCommitter does), and reports the rates.

    .venv/bin/python benchmarks/bench_commits.py [--frames 8192] [--s3-only | --local-only]
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np
from bench_schedulers import cpu_seconds
from bench_stores import BUCKET, s3_server, stored_objects

BENCH_DIR = Path("data/bench/commits")
ARRAYS = {  # name: (per-frame shape, dtype)
    "bind/vector": ((2432,), np.float16),
    "bind/vector_geom": ((2432,), np.float16),
    "refine/masks": ((64, 64), np.uint8),
    "frames/image": ((16384,), np.uint8),
}
# (chunk_frames, commit_every, manifest split: chunks per manifest shard along frames, 0 = one manifest)
CONFIGS = [(16, 32, 0), (16, 32, 64), (64, 32, 0), (256, 8, 0), (256, 32, 0), (1024, 8, 0)]


def metadata_bytes(location: str) -> tuple[int, int]:
    """(bytes under chunks/, bytes of everything else: manifests, snapshots, transactions, refs)."""
    objs = stored_objects(location)
    chunks = sum(size for key, size in objs if key.startswith("chunks/"))
    return chunks, sum(size for _, size in objs) - chunks


def drop(location: str) -> None:
    """Free what a configuration wrote (moto keeps every object in memory)."""
    if not location.startswith("s3://"):
        shutil.rmtree(location, ignore_errors=True)
        return
    import boto3

    s3 = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"], region_name="us-east-1")
    prefix = location.split("/", 3)[3]
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix):
        keys = [{"Key": o["Key"]} for o in page.get("Contents", [])]
        if keys:
            s3.delete_objects(Bucket=BUCKET, Delete={"Objects": keys})


def write_store(
    location: str, frames: int, chunk_frames: int, commit_every: int, split: int = 0
) -> dict[str, float]:
    import icechunk
    import zarr

    from pipeline.store.versioned import repository_config, storage_for

    repo = icechunk.Repository.create(storage_for(location), config=repository_config(split))
    session = repo.writable_session("main")
    root = zarr.open_group(session.store, mode="w", zarr_format=3)
    for name, (shape, dtype) in ARRAYS.items():
        root.create_array(
            name, shape=(frames, *shape), chunks=(chunk_frames, *shape), dtype=dtype, compressors=None
        )
    session.commit("arrays")
    meta_before = metadata_bytes(location)[1]
    rng = np.random.default_rng(0)
    blocks = {
        n: rng.integers(0, 255, (chunk_frames, int(np.prod(s)) * np.dtype(d).itemsize), dtype=np.uint8)
        .view(d)
        .reshape(chunk_frames, *s)
        for n, (s, d) in ARRAYS.items()
    }
    n_chunks = -(-frames // chunk_frames)
    write_s = commit_s = 0.0
    commits = 0
    cpu = cpu_seconds()
    session = repo.writable_session("main")
    root = zarr.open_group(session.store, mode="r+", zarr_format=3)
    for i in range(n_chunks):
        t = time.perf_counter()
        lo, hi = i * chunk_frames, min(frames, (i + 1) * chunk_frames)
        for name in ARRAYS:
            root[name][lo:hi] = blocks[name][: hi - lo]
        write_s += time.perf_counter() - t
        if (i + 1) % commit_every == 0 or i + 1 == n_chunks:
            t = time.perf_counter()
            session.commit(f"chunks {i + 1 - commit_every}..{i}")
            commit_s += time.perf_counter() - t
            commits += 1
            session = repo.writable_session("main")
            root = zarr.open_group(session.store, mode="r+", zarr_format=3)
    cpu = cpu_seconds() - cpu
    data, meta = metadata_bytes(location)
    meta -= meta_before
    refs = n_chunks * len(ARRAYS)
    return {
        "chunk_refs": refs,
        "commits": commits,
        "write_s": write_s,
        "commit_s": commit_s,
        "cpu_s": cpu,
        "data_MB": data / 1e6,
        "meta_KB": meta / 1e3,
        "meta_B_per_ref": meta / refs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8192)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--s3-only", action="store_true")
    where.add_argument("--local-only", action="store_true")
    ap.add_argument(
        "--only-split", action="store_true", help="only the configurations with manifest splitting"
    )
    args = ap.parse_args()
    frame_bytes = sum(int(np.prod(s)) * np.dtype(d).itemsize for s, d in ARRAYS.values())
    header = (
        "store",
        "chunk frames",
        "commit every",
        "manifest split",
        "chunk refs",
        "commits",
        "MB/s written",
        "s per commit",
        "CPU s",
        "metadata KB",
        "metadata B per chunk ref",
    )
    rows = [header]
    engines = [
        e
        for e in ("local", "s3")
        if not (args.s3_only and e == "local") and not (args.local_only and e == "s3")
    ]
    with s3_server():
        for engine in engines:
            for chunk_frames, commit_every, split in CONFIGS:
                if args.only_split and not split:
                    continue
                name = f"c{chunk_frames}_e{commit_every}_s{split}_{time.time_ns()}"
                if engine == "local":
                    location = str(BENCH_DIR / f"{name}.icechunk")
                    shutil.rmtree(location, ignore_errors=True)
                else:
                    location = f"s3://{BUCKET}/commits/{name}"
                m = write_store(location, args.frames, chunk_frames, commit_every, split)
                drop(location)
                rows.append(
                    (
                        "local disk" if engine == "local" else "S3 (moto)",
                        str(chunk_frames),
                        str(commit_every),
                        str(split or "-"),
                        str(m["chunk_refs"]),
                        str(m["commits"]),
                        f"{args.frames * frame_bytes / 1e6 / max(m['write_s'] + m['commit_s'], 1e-9):.1f}",
                        f"{m['commit_s'] / m['commits']:.3f}",
                        f"{m['cpu_s']:.1f}",
                        f"{m['meta_KB']:.0f}",
                        f"{m['meta_B_per_ref']:.0f}",
                    )
                )
                print(" | ".join(rows[-1]), flush=True)
    print(f"\n{args.frames} frames, {frame_bytes / 1e3:.1f} KB a frame raw over {len(ARRAYS)} arrays")
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))


if __name__ == "__main__":
    main()
