"""ms/frame of describe, bind, odin and maskcut on synthetic arrays of DINOv2-S/14 size.

Run: .venv/bin/python benchmarks/bench_slots.py [--frames 8] [--grid 16]
Grid 16 = 224 px at patch 14 (N=256); grid 28 = 224 px at patch 8 (N=784).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from stages import bind, describe, maskcut, odin

PATCH = 14  # DINOv2-S/14: pixels per patch side


def _scene(frames: int, grid: int, d: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Frames with 4 rectangular objects whose keys/features share a direction per object."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((frames, grid, grid), np.int8)
    q = grid // 4
    for j, (r, c) in enumerate([(0, 0), (0, 2), (2, 0), (2, 2)]):
        labels[:, r * q + 1 : r * q + q + 1, c * q + 1 : c * q + q + 1] = j + 1
    dirs = rng.normal(size=(5, d))
    x = dirs[labels.reshape(frames, -1)] + rng.normal(scale=0.5, size=(frames, grid * grid, d))
    colours = rng.integers(0, 256, size=(5, 3), dtype=np.uint8)
    image = colours[labels.repeat(PATCH, axis=1).repeat(PATCH, axis=2)]  # describe's colour term reads it
    return {
        "frames/image": image,
        "attend/feats": x.astype(np.float16),
        "attend/keys": x.astype(np.float16),
        "attend/grid_shape": np.tile(np.array([grid, grid], np.int16), (frames, 1)),
        "cluster/labels": labels,
        "frames/episode_index": np.zeros(frames, np.int64),
    }


def _time(fn, frames: int, repeat: int = 2) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return 1000 * best / frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--grid", type=int, default=16)
    ap.add_argument("--dim", type=int, default=384)
    a = ap.parse_args()
    inp = _scene(a.frames, a.grid, a.dim)
    dp, bp = describe.DescribeParams(), bind.BindParams()
    desc = describe.compute(dp, inp, {})
    state = bind.fit(bp, inp | desc)
    rows = {
        "describe": lambda: describe.compute(dp, inp, {}),
        "bind.fit": lambda: bind.fit(bp, inp | desc),
        "bind": lambda: bind.compute(bp, inp | desc, state),
        "odin (eigengap k)": lambda: odin.compute(odin.OdinParams(), inp, {}),
        "odin (k=5)": lambda: odin.compute(odin.OdinParams(k=5), inp, {}),
        "maskcut": lambda: maskcut.compute(maskcut.MaskCutParams(), inp, {}),
    }
    print(f"{a.frames} frames, grid {a.grid}x{a.grid} (N={a.grid**2}), D={a.dim}")
    for name, fn in rows.items():
        print(f"  {name:20s} {_time(fn, a.frames):8.2f} ms/frame")


if __name__ == "__main__":
    with threadpool_limits(limits=1):  # the stage contract (pipeline.engine.tasks.call_stage)
        main()
