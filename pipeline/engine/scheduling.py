"""Running a task graph on the chosen Dask scheduler, with one progress bar per stage."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import dask
from dask.callbacks import Callback
from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

from pipeline.core.errors import ConfigError

SCHEDULERS = ("threads", "processes", "distributed")


def check_scheduler(scheduler: str, gpu_resource: str = "") -> None:
    if scheduler not in SCHEDULERS and "://" not in scheduler:
        raise ConfigError(f"unknown scheduler {scheduler!r}; use {', '.join(SCHEDULERS)} or tcp://HOST:PORT")
    if gpu_resource and "://" not in scheduler:
        raise ConfigError(
            f"run.gpu_resource={gpu_resource} routes tasks to the GPU workers of a Dask cluster: pass "
            f"--scheduler tcp://HOST:PORT, with GPU workers started as `dask worker --resources "
            f"{gpu_resource}=1` (docs/scale.md); --scheduler {scheduler} has no worker resources"
        )


def _annotated(graph: dict, resources: Mapping[Any, Mapping[str, float]]) -> Any:
    """`graph` as a HighLevelGraph whose layers carry each task's resources as a Dask annotation
    (Client.get's own `resources=` applies one set to every task)."""
    from dask.highlevelgraph import HighLevelGraph, MaterializedLayer

    groups: dict[tuple, dict] = {}
    for key, task in graph.items():
        groups.setdefault(tuple(sorted((resources.get(key) or {}).items())), {})[key] = task
    layers = {
        f"soft-{i}": MaterializedLayer(tasks, annotations={"resources": dict(need)} if need else None)
        for i, (need, tasks) in enumerate(groups.items())
    }
    return HighLevelGraph(layers, {name: set() for name in layers})


def _check_resources(client: Any, scheduler: str, resources: Mapping[Any, Mapping[str, float]]) -> None:
    """Refuse, before submitting, resources no worker of the cluster offers: their tasks would wait
    for such a worker for ever."""
    wanted = {name for r in resources.values() for name in r}
    offered = {name for w in client.scheduler_info()["workers"].values() for name in w.get("resources") or {}}
    missing = sorted(wanted - offered)
    if missing:
        raise ConfigError(
            f"no worker of the cluster at {scheduler} offers the Dask resource {', '.join(missing)} that "
            f"run.gpu_resource asks for; start the GPU workers with `dask worker {scheduler} --resources "
            f"{missing[0]}=1`, or leave run.gpu_resource empty"
        )


class _Progress:
    """Per-stage tqdm bars counting frames, and per-stage wall seconds."""

    def __init__(
        self, frames_per_key: Mapping[Any, tuple[str, int]], totals: Mapping[str, int], enabled: bool
    ):
        self.frames_per_key = frames_per_key
        self.bars = {
            name: tqdm(
                total=total, desc=f"{name:<11}", unit="frame", position=i, leave=True, disable=not enabled
            )
            for i, (name, total) in enumerate(totals.items())
        }
        self.first: dict[str, float] = {}
        self.last: dict[str, float] = {}

    def started(self, key: Any) -> None:
        if key in self.frames_per_key:
            self._begin(self.frames_per_key[key][0])

    def _begin(self, stage: str) -> None:
        """A stage's clock (seconds, frames/s, ETA) starts with its first task, not with the run."""
        if stage not in self.first:
            self.first[stage] = time.perf_counter()
            self.bars[stage].reset(total=self.bars[stage].total)

    def finished(self, key: Any) -> None:
        if key not in self.frames_per_key:
            return
        stage, frames = self.frames_per_key[key]
        self._begin(stage)
        self.last[stage] = time.perf_counter()
        if frames:
            self.bars[stage].update(frames)

    def close(self) -> dict[str, float]:
        for bar in self.bars.values():
            bar.close()
        return {s: self.last[s] - self.first[s] for s in self.last}


class _Callback(Callback):
    def __init__(self, progress: _Progress, on_result: Callable[[Any], None] | None = None):
        super().__init__()
        self.progress = progress
        self.on_result = on_result

    def _pretask(self, key, dsk, state):
        self.progress.started(key)

    def _posttask(self, key, result, dsk, state, worker_id):
        if self.on_result is not None and key in self.progress.frames_per_key:
            self.on_result(result)
        self.progress.finished(key)


def execute_graph(
    graph: dict,
    targets: list,
    frames_per_key: Mapping[Any, tuple[str, int]],
    totals: Mapping[str, int],
    scheduler: str,
    workers: int,
    progress: bool,
    threads_per_worker: int = 1,
    on_result: Callable[[Any], None] | None = None,
    resources: Mapping[Any, Mapping[str, float]] | None = None,
) -> dict[str, float]:
    """Run `graph` to compute `targets`; return wall seconds per stage.

    scheduler: "threads" (default), "processes", "distributed" (a LocalCluster
    started and stopped here) or the address of an existing cluster
    ("tcp://HOST:PORT"). `on_result` gets each target's result in this process as
    it finishes (an Icechunk build merges the fork a task returns). `resources`: key -> the Dask
    worker resources its task needs (a cluster's scheduler only; check_scheduler refuses others).
    """
    bars = _Progress(frames_per_key, totals, progress)
    # Tasks limit the (process-wide) BLAS pool to one thread. Whatever ran in this process (the
    # threads scheduler, an in-process cluster) gives it back when the graph is done.
    try:
        with threadpool_limits(limits=None):
            if scheduler == "threads":
                with _Callback(bars, on_result):
                    dask.threaded.get(graph, targets, num_workers=workers)
            elif scheduler == "processes":
                with _Callback(bars, on_result):
                    dask.multiprocessing.get(graph, targets, num_workers=workers)
            elif scheduler == "distributed" or "://" in scheduler:
                _run_distributed(
                    graph, targets, bars, scheduler, workers, threads_per_worker, on_result, resources
                )
            else:
                raise ValueError(
                    f"unknown scheduler {scheduler!r}; use {', '.join(SCHEDULERS)} or tcp://HOST:PORT"
                )
    finally:
        seconds = bars.close()
    return seconds


@contextlib.contextmanager
def one_cluster(scheduler: str, workers: int, threads_per_worker: int = 1) -> Iterator[str]:
    """The scheduler to hand every `execute_graph` of one run: for "distributed", one LocalCluster
    started here and stopped at the end (its tcp:// address), so a run of many graphs (an Icechunk
    build runs one graph per stage phase) starts its worker processes once; others as given."""
    if scheduler != "distributed":
        yield scheduler
        return
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=workers, threads_per_worker=threads_per_worker, processes=True, dashboard_address=None
    ) as cluster:
        yield cluster.scheduler_address


def _run_distributed(
    graph,
    targets,
    bars: _Progress,
    scheduler: str,
    workers: int,
    threads_per_worker: int = 1,
    on_result: Callable[[Any], None] | None = None,
    resources: Mapping[Any, Mapping[str, float]] | None = None,
) -> None:
    from distributed import Client, LocalCluster, as_completed

    from pipeline.engine.worker_plugin import WarmUpPlugin

    cluster = None
    if scheduler == "distributed":
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=threads_per_worker, processes=True, dashboard_address=None
        )
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout="10s")
    try:
        # before a worker's first task, and on every worker that joins later
        client.register_plugin(WarmUpPlugin(), name="soft-warm-up")
        if resources:
            _check_resources(client, scheduler, resources)
            graph = _annotated(graph, resources)
        futures = client.get(graph, targets, sync=False)
        for fut in as_completed(futures):
            if fut.status == "error":
                for other in futures:
                    if other.key != fut.key:  # cancelling the failed one too would hide its error
                        other.cancel()
                fut.result()  # re-raises the task's exception
            if on_result is not None:
                on_result(fut.result())
            bars.finished(fut.key)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
