"""Ingest speed: frames/s of reading a 2,000-frame 224 px LeRobot video dataset, and the same frames as an
MCAP of foxglove.CompressedImage (JPEG), through the sources the `ingest` stage uses.

Run: .venv/bin/python benchmarks/bench_ingest.py [--frames 2000] [--size 224] [--chunk 64] [--threads 1 2]
The datasets are written once under data/bench/ingest/ (reused on later runs). Prints scan time,
frames/s of a full pass in chunks (sequentially, and with a thread pool like the threaded scheduler),
and the resident memory after each quarter of the pass, which should stay flat in dataset length.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import psutil

from pipeline.sources.lerobot import LeRobotSource
from pipeline.sources.mcap import McapSource

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# after `pipeline` is imported: tests/pipeline/ on sys.path would otherwise shadow it
sys.path.append(str(ROOT / "tests"))
from fixtures_data import make_lerobot_dataset, make_protobuf_mcap  # noqa: E402


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def _pass(src, n: int, chunk: int, threads: int) -> tuple[float, list[float]]:
    bounds = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]
    marks = {len(bounds) * q // 4 for q in (1, 2, 3, 4)}
    rss: list[float] = []
    t = time.perf_counter()
    if threads == 1:
        for i, (a, b) in enumerate(bounds, 1):
            out = src.read(a, b)
            assert out["image"].shape[0] == b - a
            if i in marks:
                rss.append(_rss_mb())
    else:
        with ThreadPoolExecutor(threads) as pool:
            for i, out in enumerate(pool.map(lambda ab: src.read(*ab), bounds), 1):
                assert out["image"].shape[0] > 0
                if i in marks:
                    rss.append(_rss_mb())
    return n / (time.perf_counter() - t), rss


def bench(name: str, make_src, n: int, chunk: int, threads: list[int]) -> None:
    src = make_src()
    t = time.perf_counter()
    ix = src.scan()
    scan_s = time.perf_counter() - t
    assert ix.n_frames == n, (ix.n_frames, n)
    print(f"{name}: {n} frames {ix.image_shape[0]}x{ix.image_shape[1]}, scan {scan_s:.2f} s")
    for th in threads:
        fps, rss = _pass(make_src(), n, chunk, th)  # a fresh source: nothing cached from the scan
        print(
            f"  read, chunks of {chunk}, {th} thread(s): {fps:7.0f} frames/s   RSS MB per quarter: "
            + " ".join(f"{r:.0f}" for r in rss)
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--codecs", nargs="+", default=["h264", "libsvtav1"], help="LeRobot video codecs to time")
    ap.add_argument("--out", default=str(ROOT / "data" / "bench" / "ingest"))
    args = ap.parse_args()
    out = Path(args.out)
    per = args.frames // args.episodes
    n = per * args.episodes
    size = (args.size, args.size)
    roots = {}
    for codec in args.codecs:
        lr = roots[codec] = out / f"lerobot_{codec}_{n}_{args.size}"
        if not (lr / "meta" / "info.json").is_file():
            t = time.perf_counter()
            make_lerobot_dataset(lr, episodes=args.episodes, frames=per, size=size, fps=30, vcodec=codec)
            print(f"(wrote {lr} in {time.perf_counter() - t:.0f} s)")
    mc_dir = out / f"mcap_{n}_{args.size}"
    if not mc_dir.is_dir():
        t = time.perf_counter()
        for ep in range(args.episodes):
            make_protobuf_mcap(
                mc_dir / f"episode_{ep:03d}.mcap",
                frames=per,
                size=size,
                fps=30,
                episode=ep,
                extra_topics=False,
            )
        print(f"(wrote {mc_dir} in {time.perf_counter() - t:.0f} s)")
    print(f"cpu cores: {os.cpu_count()}, start RSS {_rss_mb():.0f} MB")
    for codec, lr in roots.items():
        bench(
            f"LeRobot v3.0 video ({codec}, PyAV)",
            lambda lr=lr: LeRobotSource(lr),
            n,
            args.chunk,
            args.threads,
        )
    bench(
        "MCAP foxglove.CompressedImage (JPEG)",
        lambda: McapSource(mc_dir, action_topic="/action", state_topic="/state"),
        n,
        args.chunk,
        args.threads,
    )


if __name__ == "__main__":
    main()
