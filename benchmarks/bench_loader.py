"""Loader throughput on a real store: episodes, torch items (in memory / zarr reads), DataLoader, batches.

.venv/bin/python benchmarks/bench_loader.py [STORE]     # default data/stores/mw_hammer.zarr
"""

from __future__ import annotations

import sys
import time

import torch

from pipeline.consumers.loader import FeatureStore


def timed(label: str, n: int, fn) -> None:
    t = time.perf_counter()
    fn()
    dt = time.perf_counter() - t
    print(f"{label:<44} {dt:7.3f} s  {n / dt:9.0f} frames/s")


def main(path: str = "data/stores/mw_hammer.zarr") -> None:
    fs = FeatureStore(path)
    n = fs.n_frames
    print(f"store {path}: {n} frames, {len(fs.episode_ids)} episodes")
    timed("episodes('soft')", n, lambda: fs.episodes("soft"))
    for cache, label in ((64 << 20, "in memory"), (0, "zarr reads")):
        ds = FeatureStore(path, cache_bytes=cache).torch_dataset("soft", history=4)
        timed(f"torch items, history=4, {label}", n, lambda ds=ds: [ds[i] for i in range(len(ds))])
    ds = fs.torch_dataset("soft")
    loader = torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True, num_workers=2)
    timed("DataLoader epoch, 2 workers (incl. start)", n, lambda: list(loader))
    timed("batches(batch_size=256)", n, lambda: list(fs.batches("soft", batch_size=256)))


if __name__ == "__main__":
    main(*sys.argv[1:])
