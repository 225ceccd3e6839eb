"""The runner: reads the store's state, asks the planner (pipeline/engine/planner.py) what must run,
runs it on Dask, publishes results and applies the retention policy.

A stage that runs is rebuilt in a building folder, chunk by chunk, resuming from
completion markers, and swapped in when complete.

On an Icechunk store (pipeline/store/versioned.py) the stages run one after another, each on its
build branch: tasks write through forked sessions and return them with their results (on any
scheduler, a cluster's too), the coordinator merges them and commits in batches, and the stage's
publish is one commit that main then moves to.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import pipeline
from pipeline.core.fingerprints import code_identity, import_closure
from pipeline.core.stage import FitContext, Stage
from pipeline.engine.config import Config, ConfigError
from pipeline.engine.planner import (
    DEFAULT_RETENTION,
    INGEST,
    PublishedState,
    StagePlan,
    Status,
    describe_plan,
    group_of,
    retention_of,
)
from pipeline.engine.planner import plan as plan_stages
from pipeline.engine.registry import all_stages
from pipeline.engine.scheduling import check_scheduler, execute_graph, one_cluster
from pipeline.engine.tables import aligned
from pipeline.engine.tasks import SOURCE_PREFIX, ChunkJob, FitJob, run_chunk, run_fit, through
from pipeline.sources.base import Source, SourceIndex
from pipeline.store import Store, StoreWriter, open_writer, write_small_array
from schemas import SCHEMA_VERSION, SPECS
from schemas.specs import RETENTION


@dataclass
class StageReport:
    stage: str
    status: str
    chunks_run: int
    frames: int
    seconds: float
    reason: str = ""
    note: str = ""  # the stage's own summary line (Stage.summary), when it ran


@dataclass
class RunReport:
    store: Path
    stages: list[StageReport]
    seconds: float
    skipped: tuple[str, ...] = ()
    dropped_frames: int = 0
    dry_run: bool = False
    retention: str = DEFAULT_RETENTION
    retention_dropped: list[tuple[str, int]] = field(default_factory=list)  # (array, bytes freed)
    published: dict[str, str] = field(default_factory=dict)  # stage -> its publish snapshot (Icechunk)
    snapshot: str | None = None  # main's snapshot after the run (Icechunk)

    def chunks_run(self, stage: str) -> int:
        return next((r.chunks_run for r in self.stages if r.stage == stage), 0)

    def status(self, stage: str) -> str:
        return next((r.status for r in self.stages if r.stage == stage), "absent")

    def table(self) -> str:
        rows = [("stage", "status", "chunks", "frames", "seconds")]
        for r in self.stages:
            rows.append((r.stage, r.status, str(r.chunks_run), str(r.frames), f"{r.seconds:.1f}"))
        lines = aligned(rows)
        lines += [f"{r.stage}: {r.note}" for r in self.stages if r.note]
        lines.append(f"total {self.seconds:.1f} s, store {self.store}")
        lines += [f"published {stage}: snapshot {sid}" for stage, sid in self.published.items()]
        if self.snapshot:
            lines.append(f"snapshot {self.snapshot} (main)")
        if self.dropped_frames:
            lines.append(f"{self.dropped_frames} source frames dropped (no action/state within tolerance)")
        for s in self.skipped:
            lines.append(f"skipped: {s}")
        if self.retention_dropped:
            names = ", ".join(a for a, _ in self.retention_dropped)
            freed = sum(b for _, b in self.retention_dropped) / 2**20
            lines.append(
                f"retention {self.retention}: dropped {names} ({freed:.1f} MB; recomputed when a run needs "
                "them; --set run.retention=all keeps every intermediate)"
            )
        return "\n".join(lines)


def fit_context(index: SourceIndex) -> FitContext:
    start, stop = index.episode_bounds()
    return FitContext(
        episode_index=np.array([e.index for e in index.episodes], dtype=np.int64),
        episode_from=start,
        episode_to=stop,
        n_frames=index.n_frames,
    )


def published_state(store: Store, stages: tuple[Stage, ...]) -> PublishedState:
    """The planner's view of `store`: manifests, unfinished builds, dropped arrays, retention."""
    groups = sorted({group_of(a) for s in stages for a in s.writes + s.optional_writes})
    builds = store.unfinished_builds()
    manifests = {g: m for g in groups if (m := store.manifest(g))}
    return PublishedState(
        manifests=manifests,
        chunks={key: chunks for key, (chunks, _) in builds.items()},
        fits=frozenset(key for key, (_, fit) in builds.items() if fit),
        missing={g: frozenset(store.missing_arrays(g, m)) for g, m in manifests.items()},
        retention=store.attrs().get("retention"),
    )


def source_identity(source: Source) -> dict[str, Any]:
    """What ingest's fingerprint holds of the source: its description (file contents included) and
    the code of its reader."""
    return {
        "source": source.describe(),
        "code": code_identity(import_closure([type(source).__module__], "pipeline.sources")),
    }


def effective_retention(asked: str | None, store: Store) -> str:
    """`run.retention` when given, else what the store was last built with, else "compact"."""
    return retention_of(asked, PublishedState(retention=store.attrs().get("retention")))


def plan(
    config: Config,
    store: Store,
    source: Source,
    index: SourceIndex,
    *,
    only: str | None = None,
    from_stage: str | None = None,
    force: bool = False,
    retention: str | None = None,
) -> list[StagePlan]:
    """The planner (pipeline/engine/planner.py) over the registered stages and this store's state."""
    stages = all_stages()
    return plan_stages(
        stages,
        config,
        published_state(store, stages),
        source_identity(source),
        index.n_frames,
        only=only,
        from_stage=from_stage,
        force=force,
        retention=retention,
    )


def apply_retention(store: StoreWriter, plans: list[StagePlan], retention: str) -> list[tuple[str, int]]:
    """Drop the arrays `retention` does not keep once every enabled stage reading them is current.

    Returns (array, bytes freed) for each array dropped.
    """
    drop = RETENTION[retention]
    if not drop or not store.exists():
        return []
    live = [p for p in plans if p.status != Status.DISABLED]
    current = {
        p.stage.name
        for p in live
        if (store.manifest(group_of(p.stage.writes[0])) or {}).get("fingerprint") == p.fingerprint
    }
    owner = {a: p.stage.name for p in live for a in p.stage.writes + p.stage.optional_writes}
    published = store.published_arrays()
    dropped = []
    for p in live:
        if p.stage.name not in current:
            continue
        names = [
            a
            for a in sorted(n for n in published if n in drop and owner.get(n) == p.stage.name)
            if all(q.stage.name in current for q in live if a in q.stage.inputs(q.params))
        ]
        if names:
            dropped += store.drop_arrays(names, retention).items()
    return dropped


def run(
    config: Config,
    store_path: Path | str,
    source: Source,
    *,
    only: str | None = None,
    from_stage: str | None = None,
    force: bool = False,
    dry_run: bool = False,
    scheduler: str = "threads",
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> RunReport:
    """Bring the store at `store_path` up to date with `config`."""
    t0 = time.perf_counter()
    check_scheduler(scheduler, config.run.gpu_resource)
    store = open_writer(store_path)
    index = source.scan()
    if index.n_frames == 0:
        raise ConfigError(f"dataset {config.dataset.name}: no frames to process")
    store.check_schema()
    attrs = store.attrs()
    if attrs and attrs.get("chunk_frames") not in (None, config.run.chunk_frames):
        raise ConfigError(
            f"store {store.path} was built with run.chunk_frames={attrs['chunk_frames']}; "
            f"pass --set run.chunk_frames={attrs['chunk_frames']} or use a new --store"
        )
    retention = effective_retention(config.run.retention, store)
    kw = dict(only=only, from_stage=from_stage, force=force, retention=retention)
    if dry_run:
        plans = plan(config, store, source, index, **kw)
        echo(describe_plan(plans))
        reports = [StageReport(p.stage.name, p.status, len(p.todo), 0, 0.0, p.reason) for p in plans]
        return RunReport(
            store.path, reports, time.perf_counter() - t0, index.skipped, index.dropped_frames, True
        )
    published: dict[str, str] = {}
    # planned under the lock: another run's publish or retention cannot change the store in between
    with store.lock():
        plans = plan(config, store, source, index, **kw)
        finished = False
        try:
            if store.versioned:  # each stage published as it finishes, in one commit
                seconds = _execute_versioned(
                    config, store, source, index, plans, scheduler, progress, retention, published
                )
            else:
                seconds = _execute(config, store, source, index, plans, scheduler, progress)
            finished = True
        finally:
            # also after a failure or Ctrl-C: stages that did finish are swapped in, the rest resume later
            if not store.versioned:
                _publish_builds(store, plans)
            # an Icechunk store's stages recorded themselves in their publish commits; a commit on main
            # now would leave an unfinished build forked from an older main, and it would start over
            if finished or not store.versioned:
                _record_run(config, store, index, plans, retention)
        notes = {p.stage.name: _summary(store, p) for p in plans if p.runs}  # before retention drops inputs
        dropped = apply_retention(store, plans, retention)
    reports = []
    chunk = config.run.chunk_frames
    for p in plans:
        frames = sum(min(chunk, index.n_frames - i * chunk) for i in p.todo)
        status = {
            "stale": "recomputed",
            "forced": "recomputed",
            "resume": "resumed",
            "restore": "restored",
        }.get(p.status, p.status)
        reports.append(
            StageReport(
                p.stage.name,
                status,
                len(p.todo),
                frames,
                seconds.get(p.stage.name, 0.0),
                p.reason,
                notes.get(p.stage.name, ""),
            )
        )
    report = RunReport(
        store.path,
        reports,
        time.perf_counter() - t0,
        index.skipped,
        index.dropped_frames,
        retention=retention,
    )
    report.retention_dropped = dropped
    if store.versioned:
        report.published, report.snapshot = published, store.snapshot_id
    echo(report.table())
    return report


def _execute(config, store, source, index, plans, scheduler, progress) -> dict[str, float]:
    """Build one Dask graph over every chunk of every stage that runs, and run it."""
    by_name = {p.stage.name: p for p in plans}
    chunk = config.run.chunk_frames
    n = index.n_frames
    graph: dict[Any, Any] = {}
    targets: list[Any] = []
    frames_per_key: dict[Any, tuple[str, int]] = {}
    ctx = fit_context(index)

    def location(array_name: str) -> tuple[str, Any]:
        """Root that holds `array_name` for this run, and the upstream plan if it is being built."""
        owner = by_name[SPECS[array_name].stage]
        if owner.runs:
            return str(store.building(owner.stage.name, owner.fingerprint)), owner
        return str(store.path), None

    for p in plans:
        if not p.runs:
            continue
        s = p.stage
        # abandoned builds of other fingerprints go; a forced stage also restarts its own
        store.discard_building(s.name, keep=None if p.status == Status.FORCED else p.fingerprint)
        out_root = store.building(s.name, p.fingerprint)
        out_root.mkdir(parents=True, exist_ok=True)
        if s.name == INGEST:
            _write_episode_table(out_root, index)
        reads = _chunk_reads(p, by_name)
        fit_key = None
        if s.fit is not None:
            fit_key = ("fit", s.name)
            if p.needs_fit:
                fit_reads = _fit_reads(p, by_name)
                job = _fit_job(p, ctx, n, str(out_root), lambda r: location(r)[0], fit_reads)
                deps = _upstream_keys(fit_reads, np.asarray(job.frames) // chunk, location)
                graph[fit_key] = (run_fit, job, *deps)
                targets.append(fit_key)
                frames_per_key[fit_key] = (s.name, 0)
            else:
                fit_key = None
        first = None
        for i in p.todo:
            job = _chunk_job(
                p, i, n, chunk, str(out_root), reads, lambda r: location(r)[0], source, first is None
            )
            deps = _upstream_keys(reads, [i], location)
            if fit_key:
                deps.append(fit_key)
            if first is not None:
                deps.append(first)
            key = ("chunk", s.name, i)
            graph[key] = (run_chunk, job, *deps)
            targets.append(key)
            frames_per_key[key] = (s.name, job.stop - job.start)
            first = first or key
    if not targets:
        return {}
    totals = {p.stage.name: sum(min(chunk, n - i * chunk) for i in p.todo) for p in plans if p.runs}
    return execute_graph(
        graph,
        targets,
        frames_per_key,
        totals,
        scheduler,
        config.run.workers,
        progress,
        threads_per_worker=config.run.threads_per_worker,
        resources=gpu_resources(config, graph),
    )


def gpu_resources(config: Config, keys: Iterable[Any]) -> dict[Any, dict[str, float]] | None:
    """One unit of run.gpu_resource for every task (chunks and fit) of a stage with a device
    setting: attend's backbone, and the tensor stages that follow it onto the GPU."""
    name = config.run.gpu_resource
    if not name:
        return None
    on_device = {
        stage for stage, p in config.stage_params.items() if stage == "attend" or hasattr(p, "device")
    }
    return {k: {name: 1} for k in keys if k[1] in on_device}


def _enabled_optional(r: str, by_name: dict[str, StagePlan]) -> bool:
    return not r.startswith(SOURCE_PREFIX) and by_name[SPECS[r].stage].status != Status.DISABLED


def _chunk_reads(p: StagePlan, by_name: dict[str, StagePlan]) -> list[str]:
    """What a chunk of `p`'s stage reads: its reads and the optional ones its parameters use
    (`Stage.uses_optional`) whose stage is enabled; the planner's upstream is the same."""
    s = p.stage
    return list(s.reads) + [r for r in s.optional_used(p.params) if _enabled_optional(r, by_name)]


def _fit_reads(p: StagePlan, by_name: dict[str, StagePlan]) -> list[str]:
    """What `p`'s fit reads: its fit reads, less the optional ones its parameters ignore or whose
    stage is disabled."""
    s = p.stage
    return [r for r in s.fit_inputs(p.params) if r not in s.optional_reads or _enabled_optional(r, by_name)]


def _fit_job(
    p: StagePlan,
    ctx: FitContext,
    n: int,
    out_root: Any,
    root_of: Callable[[str], Any],
    reads: list[str],
) -> FitJob:
    s = p.stage
    frames = np.unique(np.asarray(s.select_fit_frames(p.params, ctx), dtype=np.int64))
    if frames.size == 0 or frames.min() < 0 or frames.max() >= n:
        raise ConfigError(f"stage {s.name}: fit selected no valid frames")
    fit_inputs = tuple((r, root_of(r)) for r in reads)
    return FitJob(s.name, p.params, tuple(int(f) for f in frames), out_root, fit_inputs)


def _chunk_job(
    p: StagePlan,
    i: int,
    n: int,
    chunk: int,
    out_root: Any,
    reads: list[str],
    root_of: Callable[[str], Any],
    source: Source,
    create: bool,
) -> ChunkJob:
    s = p.stage
    return ChunkJob(
        stage=s.name,
        params=p.params,
        chunk=i,
        start=i * chunk,
        stop=min(n, (i + 1) * chunk),
        n_frames=n,
        chunk_frames=chunk,
        out_root=out_root,
        inputs=tuple((r, root_of(r)) for r in reads if not r.startswith(SOURCE_PREFIX)),
        fit_root=out_root if s.fit is not None else None,
        source=source if s.name == INGEST else None,
        create=create,
    )


def _upstream_keys(reads, chunks, location) -> list[Any]:
    keys = []
    for r in reads:
        if r.startswith(SOURCE_PREFIX):
            continue
        _, owner = location(r)
        if owner is None:
            continue
        todo = set(owner.todo)
        keys += [("chunk", owner.stage.name, i) for i in sorted({int(c) for c in chunks}) if i in todo]
    return list(dict.fromkeys(keys))


def _write_episode_table(root: Any, index: SourceIndex) -> None:
    start, stop = index.episode_bounds()
    write_small_array(root, "episodes/index", np.array([e.index for e in index.episodes], dtype=np.int64))
    write_small_array(root, "episodes/from", start)
    write_small_array(root, "episodes/to", stop)
    write_small_array(root, "episodes/task", np.array([e.task for e in index.episodes], dtype=object))


def _summary(store: Store, p: StagePlan) -> str:
    """The stage's summary line from its published arrays; "" when it has none or did not publish."""
    if p.stage.summary is None:
        return ""
    try:
        return p.stage.summary(store.read_arrays(p.stage.summary_reads))
    except KeyError:  # not published (an interrupted run): nothing to summarise yet
        return ""


def _published_state(store: Store, p: StagePlan, publishing: str | None = None) -> dict[str, Any]:
    """A stage's entry in the root attributes' `stages`; `publishing`: the stage whose publish
    commit these attributes go into (current once it lands)."""
    manifest = store.manifest(group_of(p.stage.writes[0])) or {}
    fp = p.fingerprint if p.stage.name == publishing else manifest.get("fingerprint")
    return {"fingerprint": fp, "current": bool(fp) and fp == p.fingerprint, "status": p.status}


def _manifest(p: StagePlan) -> dict[str, Any]:
    """What a publish records in each of the stage's groups (the store adds the arrays it wrote)."""
    return {
        **p.identity,
        "fingerprint": p.fingerprint,
        "all_params": dataclasses.asdict(p.params),
        "chunks": p.n_chunks,
        "completed_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def _publish_builds(store: StoreWriter, plans: list[StagePlan]) -> None:
    """Swap in every stage whose build is complete (the directory layout)."""
    for p in plans:
        if not p.runs:
            continue
        done = store.completed_chunks(p.stage.name, p.fingerprint)
        if len(done) < p.n_chunks or (
            p.stage.fit is not None and not store.fit_done(p.stage.name, p.fingerprint)
        ):
            continue
        # the group freshness is read from goes last: a publish cut short never looks complete
        primary = group_of(p.stage.writes[0])
        groups = sorted(p.groups, key=lambda g: g == primary)
        store.publish(p.stage.name, p.fingerprint, groups, _manifest(p))


def _record_run(
    config: Config, store: StoreWriter, index: SourceIndex, plans: list[StagePlan], retention: str
) -> None:
    """Record the effective configuration and each stage's state in the root attributes."""
    if not store.exists():
        return  # nothing finished on a new store: leave no empty store behind
    store.set_root_attrs(**_root_attrs(config, store, index, plans, retention))


def _root_attrs(
    config: Config,
    store: Store,
    index: SourceIndex,
    plans: list[StagePlan],
    retention: str,
    publishing: str | None = None,
) -> dict[str, Any]:
    backbone = getattr(getattr(config.stage_params.get("attend"), "backbone", None), "name", None)
    return dict(
        schema_version=SCHEMA_VERSION,
        code_version=pipeline.__version__,
        dataset=config.dataset.name,
        backbone=backbone,
        chunk_frames=config.run.chunk_frames,
        retention=retention,
        n_frames=index.n_frames,
        config=config.to_dict(),
        stages={p.stage.name: _published_state(store, p, publishing) for p in plans},
        skipped=list(index.skipped),
        dropped_frames=index.dropped_frames,
        ground_truth_names={str(k): v for k, v in index.ground_truth_names.items()},
    )


# ---- an Icechunk store: one stage after another, forks merged and committed by this process --------


def _merge_fork(committer: Any) -> Callable[[Any], None]:
    """Hands each finished task's fork to the build's committer, in this process, as tasks finish
    (a cluster's workers send it back with the task's result)."""

    def merge(result: Any) -> None:
        if isinstance(result, tuple) and len(result) == 4 and result[3] is not None:
            committer.add(result[1], result[3])

    return merge


def _execute_versioned(
    config: Config,
    store: Any,
    source: Source,
    index: SourceIndex,
    plans: list[StagePlan],
    scheduler: str,
    progress: bool,
    retention: str,
    published: dict[str, str],
) -> dict[str, float]:
    """Build and publish each stage that runs, in dependency order, on its build branch; one
    LocalCluster (with --scheduler distributed) serves every stage."""
    seconds: dict[str, float] = {}
    with one_cluster(scheduler, config.run.workers, config.run.threads_per_worker) as address:
        for p in plans:
            if p.runs:
                build, seconds[p.stage.name] = _build_versioned(
                    config, store, source, index, plans, p, address, progress
                )
                root_attrs = _root_attrs(config, store, index, plans, retention, publishing=p.stage.name)
                published[p.stage.name] = store.publish_build(build, _manifest(p), p.groups, root_attrs)
    return seconds


def _build_versioned(
    config: Config,
    store: Any,
    source: Source,
    index: SourceIndex,
    plans: list[StagePlan],
    p: StagePlan,
    scheduler: str,
    progress: bool,
) -> tuple[Any, float]:
    """Run one stage's missing work on its build branch; the build and its wall seconds.

    Phases: the fit, then the first chunk (it creates the arrays the other chunks' forks open),
    then the rest; every phase's forks come from a session that has the previous phase
    committed. A failure commits the chunks that finished before it is raised."""
    chunk, n = config.run.chunk_frames, index.n_frames
    s = p.stage
    by_name = {q.stage.name: q for q in plans}
    reads, fit_reads = _chunk_reads(p, by_name), _fit_reads(p, by_name)
    inputs = {group_of(r) for r in [*reads, *fit_reads] if not r.startswith(SOURCE_PREFIX)}
    build = store.begin_build(
        s.name, p.fingerprint, p.groups, restart=p.status == Status.FORCED, inputs=inputs
    )
    # the build branch says what is done (a stale build started over)
    p.todo = [i for i in range(p.n_chunks) if i not in build.done]
    p.needs_fit = s.fit is not None and not build.fit_done
    if s.name == INGEST and not build.done:
        store.write_build(build, lambda root: _write_episode_table(root, index), "episode table")
    phases: list[list[ChunkJob | FitJob]] = []
    if p.needs_fit:
        phases.append([_fit_job(p, fit_context(index), n, None, lambda r: None, fit_reads)])
    jobs = [_chunk_job(p, i, n, chunk, None, reads, lambda r: None, source, False) for i in p.todo]
    if jobs and not build.done:
        phases.append([dataclasses.replace(jobs[0], create=True)])
        jobs = jobs[1:]
    phases.append(jobs)
    seconds = 0.0
    for phase in filter(None, phases):
        committer = store.committer(build)
        graph: dict[Any, Any] = {}
        frames_per_key: dict[Any, tuple[str, int]] = {}
        for job in phase:
            if isinstance(job, FitJob):
                key, fn, frames = ("fit", s.name), run_fit, 0
            else:
                key, fn, frames = ("chunk", s.name, job.chunk), run_chunk, job.stop - job.start
            graph[key] = (fn, through(job, committer.fork(), s.fit is not None))
            frames_per_key[key] = (s.name, frames)
        total = {s.name: sum(f for _, f in frames_per_key.values())}
        try:
            took = execute_graph(
                graph,
                list(graph),
                frames_per_key,
                total,
                scheduler,
                config.run.workers,
                progress,
                threads_per_worker=config.run.threads_per_worker,
                on_result=_merge_fork(committer),
                resources=gpu_resources(config, graph),
            )
        finally:
            committer.flush()  # what finished stays, also when a chunk failed
        seconds += took.get(s.name, 0.0)
    return build, seconds
