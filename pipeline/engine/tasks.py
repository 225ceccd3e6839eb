"""What one Dask task does: read a chunk's inputs, call the stage, write its chunk, mark it done.

Tasks run in threads, in other processes or on other machines, so a job is a
small picklable description and the stage is looked up by name on the worker.

A job's roots are building folders (paths), or for an Icechunk store one forked session that the
task reads and writes through and returns: the coordinator merges and commits it (runner.py).
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController, threadpool_limits

from pipeline.core.stage import Stage
from pipeline.store import create_frame_array, mark_chunk_done, open_root, write_small_array
from schemas import SPECS

SOURCE_PREFIX = "source/"
FIT_GROUP = "fit"
REFERENCE_FRAMES = "reference_frames"  # (m,) int64 global frame indices a fitted stage drew


class StageError(RuntimeError):
    """A stage failed on a chunk; the message names stage, frames and episodes."""


@dataclass(frozen=True)
class ChunkJob:
    stage: str
    params: Any
    chunk: int
    start: int
    stop: int
    n_frames: int
    chunk_frames: int
    out_root: Any  # building folder (a zarr hierarchy), or an Icechunk fork
    inputs: tuple[tuple[str, Any], ...]  # (array name, root it lives under)
    fit_root: Any  # where the fit state of this stage lives
    source: Any = None  # the ingest stage reads from the source
    create: bool = False  # the first chunk to run creates the arrays; the others depend on it


@dataclass(frozen=True)
class FitJob:
    stage: str
    params: Any
    frames: tuple[int, ...]
    out_root: Any
    inputs: tuple[tuple[str, Any], ...]


# Modules a task may import lazily, in one thread, while another thread of the same worker uses them
# without importing: scikit-learn's KMeans reads sys.modules["pandas"].DataFrame, and pandas arrives
# with pyarrow.dataset, which the LeRobot reader's pq.read_table imports on first use.
WARM_MODULES = ("pandas", "pyarrow.dataset", "pipeline.engine.registry")
_warm_lock = threading.Lock()
_warm_done = False


def warm_up() -> None:
    """Import, once per process and under a lock, every module a task may import lazily.

    ``import`` blocks until a module another thread is importing is complete, but a reader of
    ``sys.modules`` does not: KMeans then sees a half-initialised pandas ("partially initialized
    module 'pandas' has no attribute 'DataFrame'"). Importing them before any stage code runs
    closes that window. The runner also calls this from a Dask worker plugin, before a worker's
    first task (pipeline/engine/scheduling.py); the call at the top of each task covers the
    threads and processes schedulers and is a flag check after the first.

    Every stage module is imported too (`all_stages`), with what each imports at its top
    (scikit-learn, scipy), so two threads never load a stage for the first time together. A
    source's module needs no entry: unpickling the task's source object imports it.
    """
    global _warm_done
    if _warm_done:
        return
    with _warm_lock:
        if not _warm_done:
            for name in WARM_MODULES:
                importlib.import_module(name)
            importlib.import_module("pipeline.engine.registry").all_stages()
            _warm_done = True


def through(job: ChunkJob | FitJob, fork: Any, fitted: bool) -> ChunkJob | FitJob:
    """The same job reading and writing every root through `fork` (an Icechunk store: the stage's
    build branch holds its inputs, published upstream, and receives its writes); `fitted`: the
    stage has fit state, which a chunk reads from the same fork."""
    kw: dict[str, Any] = {"out_root": fork, "inputs": tuple((name, fork) for name, _ in job.inputs)}
    if isinstance(job, ChunkJob):
        kw["fit_root"] = fork if fitted else None
    return dataclasses.replace(job, **kw)


def finish(root: Any, chunk: int | str) -> Any:
    """A building folder gets the chunk's completion marker; an Icechunk fork goes back to the
    coordinator, which merges and commits it."""
    if isinstance(root, str | Path):
        mark_chunk_done(Path(root), chunk)
        return None
    return root


def one_thread_pools() -> None:
    """Limit this worker's BLAS/OpenMP pools to one thread (see the stage contract). Left in place:
    every task sets the same value, so concurrent tasks never race on a restore."""
    threadpool_limits(limits=1)


_pools: tuple[int, ThreadpoolController] | None = None  # (len(sys.modules) when scanned, controller)


def one_thread_while() -> Any:
    """A context holding the BLAS/OpenMP pools to one thread, restored after.

    `threadpool_limits` scans every loaded shared library on each entry (8 ms here): 6 stages an
    online batch made that a tenth of a rollout step's feature time. The scan is kept and redone
    only after an import, which is how a new pool (scikit-learn's OpenMP, scipy's BLAS) arrives."""
    global _pools
    loaded = len(sys.modules)
    if _pools is None or _pools[0] != loaded:
        _pools = (loaded, ThreadpoolController())
    return _pools[1].limit(limits=1)


def lookup_stage(name: str) -> Stage:
    from pipeline.engine.registry import stage_by_name

    return stage_by_name(name)


def read_inputs(
    inputs: tuple[tuple[str, Any], ...], rows: slice | np.ndarray, optional: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    """Read `rows` of each input; an optional input its producer did not write is left out."""
    out = {}
    for name, root in inputs:
        g = open_root(root)
        if name in optional and name not in g:
            continue
        arr = g[name]
        out[name] = arr[rows] if isinstance(rows, slice) else arr.get_orthogonal_selection((rows,))
    return out


def read_fit_state(fit_root: Any, stage: str) -> dict[str, np.ndarray]:
    if fit_root is None:
        return {}
    if isinstance(fit_root, str | Path):
        g = open_root(Path(fit_root) / stage / FIT_GROUP)
    else:
        g = open_root(fit_root)[f"{stage}/{FIT_GROUP}"]
    return {name: arr[...] for name, arr in g.arrays()}


def run_fit(job: FitJob, *_deps: Any) -> tuple[str, str, int, Any]:
    warm_up()
    stage = lookup_stage(job.stage)
    inputs = read_inputs(job.inputs, np.asarray(job.frames, dtype=np.int64), stage.optional_reads)
    one_thread_pools()
    try:
        state = stage.fit(job.params, inputs)
    except Exception as e:
        raise StageError(
            f"stage {job.stage} failed fitting on {len(job.frames)} reference frames: {e}"
        ) from e
    # The frames a stage fitted on are recorded beside its state: evaluations must not score them.
    state = {**state, REFERENCE_FRAMES: np.asarray(job.frames, dtype=np.int64)}
    for key, value in state.items():
        write_small_array(job.out_root, f"{job.stage}/{FIT_GROUP}/{key}", np.asarray(value))
    return (job.stage, "fit", len(job.frames), finish(job.out_root, "fit"))


def call_stage(
    stage: Stage, params: Any, inputs: dict[str, np.ndarray], state: dict[str, np.ndarray], n: int, where: str
) -> dict[str, np.ndarray]:
    """One call of a stage under its contract, the same for a Dask chunk and an online batch: BLAS and
    OpenMP pools on one thread (restored after), every declared write returned, each to its spec,
    one row per frame. `where` names the frames in errors.

    A Dask task has already pinned its pools (`one_thread_pools`), so the limit changes nothing there.
    An online batch (eval-bc's rollouts) runs in the caller's process with every core's threads:
    there scikit-learn's k-means and numpy's small products on 2 busy cores waited on their pools
    for most of cluster's 90-100 ms a frame, against 6 ms on one thread (docs/eval.md)."""
    try:
        with one_thread_while():
            outputs = stage.compute(params, inputs, state)
    except Exception as e:
        raise StageError(f"stage {stage.name} failed on {where}: {e}") from e
    missing = set(stage.writes) - set(outputs)
    if missing:
        raise StageError(f"stage {stage.name} returned no {', '.join(sorted(missing))}")
    checked = {}
    for name, value in outputs.items():
        value = np.asarray(value)
        try:
            SPECS[name].check(value)
        except ValueError as e:
            raise StageError(f"stage {stage.name}, {where}: {e}") from None
        if value.shape[0] != n:
            raise StageError(f"stage {stage.name} returned {value.shape[0]} rows of {name} for {n} frames")
        checked[name] = value
    return checked


def run_chunk(job: ChunkJob, *_deps: Any) -> tuple[str, int, int, Any]:
    warm_up()
    stage = lookup_stage(job.stage)
    rows = slice(job.start, job.stop)
    if job.source is not None:
        raw = job.source.read(job.start, job.stop)
        inputs = {SOURCE_PREFIX + k: v for k, v in raw.items()}
    else:
        inputs = read_inputs(job.inputs, rows, stage.optional_reads)
    state = read_fit_state(job.fit_root, job.stage)
    one_thread_pools()
    n = job.stop - job.start
    outputs = call_stage(stage, job.params, inputs, state, n, f"frames {job.start}..{job.stop - 1}")
    for name, value in outputs.items():
        if job.create:
            arr = create_frame_array(
                job.out_root, name, job.n_frames, value.shape[1:], job.chunk_frames, sample=value
            )
        else:
            arr = open_root(job.out_root, "r+")[name]
            if arr.shape[1:] != value.shape[1:]:
                raise StageError(
                    f"stage {job.stage}, frames {job.start}..{job.stop - 1}: {name} rows have shape "
                    f"{value.shape[1:]}, earlier frames {arr.shape[1:]}"
                )
        arr[rows] = value
    return (job.stage, job.chunk, n, finish(job.out_root, job.chunk))
