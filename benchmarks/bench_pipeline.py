"""Full pipeline through the real runner vs the bare backbone forward, on the same frames.

On the first N frames (default 64) of the built-in mw_hammer dataset at 224 px:

1. forward only: timm `forward_features` of the embedded dinov2_vits14 on those frames (batches of
   attend.batch_size, the attend stage's torch thread count), measured before and after the run;
2. the full pipeline: `pipeline.engine.runner.run` (threads scheduler) into a fresh store under data/bench/,
   every stage new, CRF on; its frames/s and the ratio to (1) (goal >= 0.7);
3. per stage: the runner's wall span (first chunk start to last chunk end; spans overlap, stages run
   side by side) and, separately, the stage's own compute ms/frame re-run on the store's arrays one
   chunk at a time through the runner's `call_stage` (one-thread BLAS/OpenMP pools, the stage
   contract; fit timed apart, under the same limit);
4. a re-run on the complete store (every stage fresh): seconds after start-up (config, source scan,
   plan), and the contact sheet `write_report` writes at the end of `soft features`.

    .venv/bin/python benchmarks/bench_pipeline.py [--frames 64] [--set refine.n_iter=5] [--profile FILE]
        [--blas-threads 1 --openmp-threads 1]

Times are wall and process CPU (all threads); on a machine shared with other work the CPU ratio
is the steadier figure. --blas-threads/--openmp-threads cap numpy/scipy OpenBLAS and OpenMP
(scikit-learn k-means) in this process: multi-threaded BLAS on 256x256 eigenproblems inside two
Dask worker threads oversubscribes the cores and costs 10-30x (odin, maskcut, cluster).

The backbone is loaded (and its lru_cache warmed) before anything is timed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from pipeline.engine.config import build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.planner import is_enabled
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import RunReport, run
from pipeline.engine.tasks import SOURCE_PREFIX, call_stage, read_fit_state, read_inputs
from pipeline.sources.base import EpisodeInfo, SourceIndex
from pipeline.viz.masks import write_report

BENCH_DIR = Path("data/bench/pipeline")


@dataclasses.dataclass
class FirstFrames:
    """The first `n` global frames of a source (whole episodes, then part of the next)."""

    inner: object
    n: int

    def describe(self) -> dict:
        return {**self.inner.describe(), "first_frames": self.n}

    def scan(self) -> SourceIndex:
        index = self.inner.scan()
        kept, left = [], self.n
        for e in index.episodes:
            if left <= 0:
                break
            kept.append(EpisodeInfo(e.index, min(e.length, left), e.task))
            left -= kept[-1].length
        return dataclasses.replace(index, episodes=tuple(kept))

    def read(self, start: int, stop: int) -> dict[str, np.ndarray]:
        return self.inner.read(start, stop)


def forward_only(frames: np.ndarray, attend_params) -> tuple[float, float]:
    """(wall, process CPU) seconds of the bare timm forward over `frames` (one warm-up batch first)."""
    from stages.attend import _load, _threads, preprocess

    loaded = _load(attend_params.backbone)
    bs = attend_params.batch_size
    with _threads(attend_params.threads), torch.inference_mode():
        x = preprocess(frames[:bs], loaded.info, attend_params.backbone.input_size, loaded.device)
        loaded.model.forward_features(x)
        t, c = time.perf_counter(), time.process_time()
        for s in range(0, len(frames), bs):
            x = preprocess(frames[s : s + bs], loaded.info, attend_params.backbone.input_size, loaded.device)
            loaded.model.forward_features(x)
        if loaded.device.type == "cuda":
            torch.cuda.synchronize(loaded.device)
        return time.perf_counter() - t, time.process_time() - c


def stage_compute_times(config, store: Path, source, n: int) -> dict[str, tuple[float, float, float]]:
    """stage -> (compute CPU seconds over all frames, fit CPU seconds, compute wall seconds), run
    sequentially on the store's arrays. Process CPU seconds (all threads) are less disturbed by
    other load on the machine; wall is what counts for work on an accelerator."""
    chunk = config.run.chunk_frames
    out: dict[str, tuple[float, float]] = {}
    for s in all_stages():
        if not is_enabled(s, config):
            continue
        params = config.params(s.name)
        names = [r for r in s.chunk_inputs(params) if not r.startswith(SOURCE_PREFIX)]
        inputs_spec = tuple((r, str(store)) for r in names)
        fit_s = 0.0
        state = {}
        if s.fit is not None:
            from pipeline.engine.runner import fit_context

            frames = np.unique(np.asarray(s.select_fit_frames(params, fit_context(source.scan()))))
            fit_in = read_inputs(
                tuple((r, str(store)) for r in s.fit_inputs(params)), frames, s.optional_reads
            )
            t = time.process_time()
            with threadpool_limits(limits=1):  # as run_fit runs it (the stage contract)
                s.fit(params, fit_in)
            fit_s = time.process_time() - t
            state = read_fit_state(str(store), s.name)
        total = wall = 0.0
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            if s.name == "ingest":
                t, w = time.process_time(), time.perf_counter()
                raw = source.read(start, stop)
                inputs = {SOURCE_PREFIX + k: v for k, v in raw.items()}
                call_stage(s, params, inputs, state, stop - start, f"frames {start}..{stop - 1}")
            else:
                inputs = read_inputs(inputs_spec, slice(start, stop), s.optional_reads)
                t, w = time.process_time(), time.perf_counter()
                # as a Dask chunk runs it: the stage contract's one-thread pools, the output checks
                call_stage(s, params, inputs, state, stop - start, f"frames {start}..{stop - 1}")
            total += time.process_time() - t
            wall += time.perf_counter() - w
        out[s.name] = (total, fit_s, wall)
    return out


def tensor_backends(config) -> str:
    """Where each stage with tensor code runs in this configuration."""
    from pipeline.models.devices import resolve_device, tensor_device

    parts = [f"attend {resolve_device(config.params('attend').backbone.device)}"]
    for name, cpu_impl in (("cluster", "numpy"), ("refine", "pydensecrf")):
        p = config.params(name)
        device = tensor_device(p.backend, p.device)
        parts.append(f"{name} {'torch on ' + str(device) if device is not None else cpu_impl + ' on cpu'}")
    parts.append(f"background {resolve_device(config.params('background').device)}")
    return ", ".join(parts)


def table(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths))) for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="mw_hammer")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--scheduler", default="threads")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--profile", metavar="FILE", help="cProfile the pipeline run into FILE (.prof)")
    ap.add_argument(
        "--blas-threads",
        type=int,
        default=0,
        help="cap numpy/scipy OpenBLAS threads for the whole run (threadpoolctl; 0: leave as is). "
        "torch's MKL/OpenMP threads are not affected",
    )
    ap.add_argument(
        "--openmp-threads",
        type=int,
        default=0,
        help="cap OpenMP pools (scikit-learn's k-means, torch outside attend, which sets its own count)",
    )
    args = ap.parse_args()

    # retention all: the per-stage timing below re-reads every intermediate from the store
    sets = [f"ingest.size={args.size}", "run.retention=all", *args.set]
    config = build_config(args.dataset, list(all_stages()), sets)
    # after the stages are imported: threadpoolctl caps only the BLAS/OpenMP libraries already loaded
    caps = [
        threadpool_limits(c, user_api=api)
        for api, c in (("blas", args.blas_threads), ("openmp", args.openmp_threads))
        if c
    ]
    source = FirstFrames(open_source(config.dataset, progress=False), args.frames)
    n = source.scan().n_frames
    frames = source.read(0, n)["image"]
    attend = config.params("attend")
    if frames.shape[1:3] != (args.size, args.size):  # the bare forward sees what attend will see
        from stages.ingest import compute as ingest_compute

        raw = {SOURCE_PREFIX + k: v for k, v in source.read(0, n).items()}
        frames = ingest_compute(config.params("ingest"), raw, {})["frames/image"]

    fwd1 = forward_only(frames, attend)  # also loads and caches the backbone
    store = BENCH_DIR / f"{args.dataset}_{n}.zarr"
    shutil.rmtree(store, ignore_errors=True)
    shutil.rmtree(store.with_name(store.name + ".soft"), ignore_errors=True)
    cpu0 = time.process_time()
    quiet = dict(progress=False, echo=lambda s: None, scheduler=args.scheduler)
    if args.profile:
        import cProfile

        prof = cProfile.Profile()
        report: RunReport = prof.runcall(run, config, store, source, **quiet)
        prof.dump_stats(args.profile)
    else:
        report = run(config, store, source, **quiet)
    pipe_cpu = time.process_time() - cpu0
    fwd2 = forward_only(frames, attend)
    fwd = statistics.mean([fwd1[0], fwd2[0]])
    fwd_cpu = statistics.mean([fwd1[1], fwd2[1]])

    t = time.perf_counter()
    config2 = build_config(args.dataset, list(all_stages()), sets)
    source2 = FirstFrames(open_source(config2.dataset, progress=False), args.frames)
    rerun = run(config2, store, source2, **quiet)
    rerun_wall = time.perf_counter() - t
    t = time.perf_counter()
    html = write_report(store, frames_per_episode=3)
    report_s = time.perf_counter() - t

    compute = stage_compute_times(config, store, source, n)

    device = attend.backbone.device
    threads = attend.threads or len(os.sched_getaffinity(0))
    load = os.getloadavg()[0]
    print(
        f"bench_pipeline: {args.dataset}, {n} frames at {args.size} px, scheduler {args.scheduler}, "
        f"{config.run.workers} workers, chunk {config.run.chunk_frames}, device {device}, "
        f"torch threads {threads}, BLAS/OpenMP caps {args.blas_threads or '-'}/{args.openmp_threads or '-'}, "
        f"load avg {load:.1f}, sets {' '.join(sets)}"
    )
    print(f"tensor stages: {tensor_backends(config)}")
    rows = [
        ("stage", "status", "runner span s", "compute CPU ms/frame", "compute wall ms/frame", "fit CPU s")
    ]
    for r in report.stages:
        c, f, w = compute.get(r.stage, (0.0, 0.0, 0.0))
        rows.append(
            (
                r.stage,
                r.status,
                f"{r.seconds:.2f}",
                f"{1000 * c / n:.1f}" if r.stage in compute else "-",
                f"{1000 * w / n:.1f}" if r.stage in compute else "-",
                f"{f:.2f}" if f else "-",
            )
        )
    total_compute = sum(c + f for c, f, _ in compute.values())
    total_wall = sum(w for _, _, w in compute.values())
    rows.append(("sum", "", "", f"{1000 * total_compute / n:.1f}", f"{1000 * total_wall / n:.1f}", ""))
    print(table(rows))
    fps_fwd = n / fwd
    fps_pipe = n / report.seconds
    print(
        f"forward only (bare timm)    : {fps_fwd:7.2f} frames/s  ({fwd1[0]:.2f} s before, {fwd2[0]:.2f} s after "
        f"the run; CPU {1000 * fwd_cpu / n:.0f} ms/frame)"
    )
    print(
        f"full pipeline (runner.run)  : {fps_pipe:7.2f} frames/s  ({report.seconds:.2f} s, every stage new; "
        f"CPU {1000 * pipe_cpu / n:.0f} ms/frame)"
    )
    print(f"ratio pipeline / forward    : {fps_pipe / fps_fwd:7.3f}  wall (goal >= 0.7)")
    print(f"ratio by CPU time           : {fwd_cpu / pipe_cpu:7.3f}  forward CPU / pipeline CPU")
    print(
        f"sum of stage compute        : {n / total_compute:7.2f} frames/s of CPU time, one stage after another"
    )
    fresh = all(r.status in ("fresh", "disabled") for r in rerun.stages)
    print(
        f"re-run, complete store      : {rerun.seconds:.2f} s in runner.run, {rerun_wall:.2f} s after start-up "
        f"(config + source + run); all fresh: {fresh}"
    )
    print(f"contact sheet write_report  : {report_s:.2f} s -> {html}")
    del caps  # this benchmark process only, never library code


if __name__ == "__main__":
    main()
