"""ms/frame of the object-discovery stages (background, cluster, refine) at 224 px.

Shapes as the attend stage writes them: DINOv2-S/14 (16x16 = 256 patches) and ViT-S/8
(28x28 = 784 patches), 384-wide keys, 6 heads. Inputs are synthetic but structured like
real ones (a few objects on a background, rollout-like affinities), so the clustering
does real work: the eigengap picks k and k-means runs. Stages run as the runner runs them, with
the BLAS and OpenMP pools on one thread (the stage contract). Run:

    .venv/bin/python benchmarks/bench_discovery.py [--frames 8] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from threadpoolctl import threadpool_limits

from stages import background, cluster, refine

SIZE, DK, HEADS = 224, 384, 6
BACKBONES = {"DINOv2-S/14": 14, "ViT-S/8": 8}


def _scene(grid: int, rng: np.random.Generator) -> np.ndarray:
    """(grid, grid) ids: 4 rectangular objects on background 0."""
    ids = np.zeros((grid, grid), np.int64)
    for k in range(1, 5):
        h, w = rng.integers(grid // 8, grid // 3, size=2)
        r, c = rng.integers(0, grid - h), rng.integers(0, grid - w)
        ids[r : r + h, c : c + w] = k
    return ids


def _inputs(n_frames: int, grid: int, seed: int) -> tuple[dict, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = grid * grid
    protos = rng.normal(size=(5, DK))
    keys, attn, rollout, ids_all = [], [], [], []
    for _ in range(n_frames):
        ids = _scene(grid, rng).ravel()
        keys.append(protos[ids] + 0.5 * rng.normal(size=(n, DK)))
        attn.append(np.where(ids > 0, 1.0, 0.05) * rng.random((HEADS, n)))
        same = ids[:, None] == ids[None, :]
        r = same * rng.uniform(0.3, 1.0, (n, n)) + 0.05 * rng.random((n, n))
        rollout.append(r / r.sum(1, keepdims=True) + np.eye(n))
        ids_all.append(ids)
    inputs = {
        "attend/keys": np.stack(keys).astype(np.float16),
        "attend/cls_attn": np.stack(attn).astype(np.float16),
        "attend/artifact": np.zeros((n_frames, n), bool),
        "attend/rollout": np.stack(rollout).astype(np.float16),
        "attend/grid_shape": np.tile(np.array([grid, grid], np.int16), (n_frames, 1)),
        "frames/episode_index": np.zeros(n_frames, np.int64),
        "frames/frame_index": np.arange(n_frames, dtype=np.int64),
    }
    return inputs, np.stack(ids_all)


def _image(ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    grid = int(np.sqrt(ids.size))
    colours = rng.integers(0, 256, size=(5, 3))
    up = np.kron(ids.reshape(grid, grid), np.ones((SIZE // grid, SIZE // grid), np.int64))
    return np.clip(colours[up] + rng.normal(0, 6, (SIZE, SIZE, 3)), 0, 255).astype(np.uint8)


def _time(fn, repeat: int) -> tuple[float, float]:
    """Median wall and CPU seconds of `fn` (CPU counts every thread: an OpenMP pool that waits
    busy shows up there, and wall times swing with the machine's load)."""
    fn()  # warm-up (imports, caches)
    runs = []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        runs.append((time.perf_counter() - t, time.process_time() - c))
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    f = args.frames
    print(f"{'backbone':<12} {'N':>4}  {'stage':<30} {'ms/frame':>9} {'CPU ms/frame':>13}")
    for name, patch in BACKBONES.items():
        grid = SIZE // patch
        n = grid * grid
        inputs, ids = _inputs(f, grid, seed=0)
        ref, _ = _inputs(30, grid, seed=1)
        bp = background.Params()
        t_fit = _time(lambda ref=ref, bp=bp: background.fit(bp, ref), 1)
        state = background.fit(bp, ref)
        t_bg = _time(
            lambda inputs=inputs, bp=bp, state=state: background.compute(bp, inputs, state), args.repeat
        )
        keep = ids > 0  # (F, N)
        cp = cluster.Params()
        kept = {**inputs, "background/keep": keep}
        t_cl = _time(lambda kept=kept, cp=cp: cluster.compute(cp, kept, {}), args.repeat)
        t_cl_all = _time(lambda inputs=inputs, cp=cp: cluster.compute(cp, inputs, {}), args.repeat)
        labels = cluster.compute(cp, kept, {})["cluster/labels"]
        rng = np.random.default_rng(2)
        images = np.stack([_image(i, rng) for i in ids])
        rp = refine.Params()
        rin = {"frames/image": images, "cluster/labels": labels}
        t_rf = _time(lambda rin=rin, rp=rp: refine.compute(rp, rin, {}), args.repeat)
        n_obj = float(np.mean(cluster.compute(cp, kept, {})["cluster/n_objects"]))
        rows = [
            ("background fit (30 refs, once)", t_fit, 1),
            ("background", t_bg, f),
            (f"cluster ({keep.mean():.0%} kept, k~{n_obj:.1f})", t_cl, f),
            ("cluster (all patches, SOFT*)", t_cl_all, f),
            (f"refine CRF {SIZE}px, {rp.n_iter} it", t_rf, f),
        ]
        for stage, (wall, cpu), per in rows:
            unit = " (ms in all)" if per == 1 else ""
            print(f"{name:<12} {n:>4}  {stage:<30} {wall / per * 1000:>9.1f} {cpu / per * 1000:>13.1f}{unit}")


if __name__ == "__main__":
    with threadpool_limits(limits=1):  # the stage contract (pipeline.engine.tasks.call_stage)
        main()
