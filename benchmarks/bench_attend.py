"""Frames/s of the bare timm forward vs the `attend` stage on the same frames.

The bare forward is `model.forward_features` on already-normalised tensors with
timm's fused attention; the stage adds what SOFT needs: uint8 -> normalised
input, unfused attention with hooks on every layer, rollout over all layers,
artifact handling and the float16 numpy outputs. Goal: ratio >= 0.85. The last row is the
stage with `backbone.precision=bfloat16` (the forward under autocast; docs/attend.md).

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


def bench(fns: dict[str, object], repeats: int, device: torch.device) -> dict[str, tuple[float, float]]:
    """Best (wall, CPU) seconds of each function over `repeats` interleaved rounds after one
    warm-up round. On a shared CPU the process's CPU time is the steadier measure: other
    load stretches wall time but not the work done; on a GPU wall time is what counts."""
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for r in range(repeats + 1):
        for k, fn in fns.items():
            w, c = time.perf_counter(), time.process_time()
            fn()
            _sync(device)
            if r:
                times[k].append((time.perf_counter() - w, time.process_time() - c))
    return {k: (min(t[0] for t in v), min(t[1] for t in v)) for k, v in times.items()}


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
    bf16 = dataclasses.replace(params, backbone=dataclasses.replace(params.backbone, precision="bfloat16"))
    fns = {"bare": bare, "stage": stage, "norollout": lambda: stage(no_rollout), "bf16": lambda: stage(bf16)}
    t = bench(fns, args.repeats, device)
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu, {torch.get_num_threads()} threads"
    )
    print(
        f"bench_attend: {args.backbone}, {args.frames} frames at {args.size} px, batch {args.batch_size}, {name}"
    )
    print(f"  {'':28s} {'wall frames/s':>14s} {'ratio':>6s} {'CPU-s/frame':>12s} {'ratio':>6s}")
    for key, label in (
        ("bare", "bare timm forward_features"),
        ("stage", "attend stage"),
        ("norollout", "attend, rollout off"),
        ("bf16", "attend, bfloat16 forward"),
    ):
        wall, cpu = t[key]
        print(
            f"  {label:28s} {args.frames / wall:14.2f} {t['bare'][0] / wall:6.3f} "
            f"{cpu / args.frames:12.3f} {t['bare'][1] / cpu:6.3f}"
        )
    print("  ratio = bare / attend time (goal >= 0.85)")


if __name__ == "__main__":
    main()
