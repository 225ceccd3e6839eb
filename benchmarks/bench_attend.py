"""Frames/s of the bare timm forward vs the `attend` stage on the same frames.

The bare forward is `model.forward_features` on already-normalised tensors with
timm's fused attention; the stage adds what SOFT needs: uint8 -> normalised
input, unfused attention with hooks on every layer, rollout over all layers,
artifact handling and the float16 numpy outputs. Goal: ratio >= 0.85.

    .venv/bin/python benchmarks/bench_attend.py [--frames 64] [--batch-size 16] [--device auto]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from stages.attend import BackboneParams, Params, _load, compute, preprocess


def synthetic_frames(n: int, size: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    base = np.stack([xx * 200 + 20, yy * 200 + 20, (xx + yy) * 90 + 20], -1)
    return np.clip(base[None] + rng.normal(0, 20, (n, size, size, 3)), 0, 255).astype(np.uint8)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(fns: dict[str, object], repeats: int, device: torch.device) -> dict[str, float]:
    """Best wall time of each function over `repeats` interleaved rounds, after one warm-up
    round: interleaving and the minimum keep other load on a shared machine from favouring one."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(repeats + 1):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            _sync(device)
            if r:
                times[k].append(time.perf_counter() - t)
    return {k: min(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="dinov2_vits14")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()

    params = Params(
        backbone=BackboneParams(name=args.backbone, device=args.device), batch_size=args.batch_size
    )
    loaded = _load(params.backbone)
    model, info, device = loaded.model, loaded.info, loaded.device
    frames = synthetic_frames(args.frames, args.size)
    x_all = preprocess(frames, info, 0, device)

    def bare() -> None:
        with torch.inference_mode():
            for s in range(0, len(x_all), args.batch_size):
                model.forward_features(x_all[s : s + args.batch_size])

    def stage(p: Params = params) -> None:
        compute(p, {"frames/image": frames}, {})

    no_rollout = dataclasses.replace(params, rollout_dtype="none")
    t = bench({"bare": bare, "stage": stage, "norollout": lambda: stage(no_rollout)}, args.repeats, device)
    fps = {k: args.frames / v for k, v in t.items()}
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu, {torch.get_num_threads()} threads"
    )
    print(
        f"bench_attend: {args.backbone}, {args.frames} frames at {args.size} px, batch {args.batch_size}, {name}"
    )
    print(f"  bare timm forward_features : {fps['bare']:8.1f} frames/s")
    print(
        f"  attend stage compute       : {fps['stage']:8.1f} frames/s   ratio {fps['stage'] / fps['bare']:.3f} (goal >= 0.85)"
    )
    print(
        f"  attend, rollout off        : {fps['norollout']:8.1f} frames/s   ratio {fps['norollout'] / fps['bare']:.3f}"
    )


if __name__ == "__main__":
    main()
