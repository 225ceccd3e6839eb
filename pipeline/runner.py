"""The runner: plans which stages and chunks must run, runs them on Dask, publishes results.

Each stage's fingerprint is a hash of its name, its result-defining parameters,
its code version and the fingerprints of the stages it reads (the ingest stage:
the source's description instead). A stage whose published fingerprint matches
is fresh and skipped; otherwise it is rebuilt in a building folder, chunk by
chunk, resuming from completion markers, and swapped in when complete.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

import pipeline
from pipeline.config import Config, ConfigError, fingerprint_params
from pipeline.fingerprints import code_identity, import_closure
from pipeline.lock import StoreLock
from pipeline.registry import all_stages, downstream_of, producers
from pipeline.scheduling import check_scheduler, execute_graph
from pipeline.sources.base import Source, SourceIndex
from pipeline.stage import FitContext, Stage
from pipeline.store import Store, write_small_array
from pipeline.tables import aligned
from pipeline.tasks import SOURCE_PREFIX, ChunkJob, FitJob, run_chunk, run_fit
from schemas import SCHEMA_VERSION, SPECS
from schemas.specs import RETENTION

INGEST = "ingest"
DEFAULT_RETENTION = "compact"


class Status(StrEnum):
    """What the planner decided for a stage (a str: reports and tests compare with plain names)."""

    FRESH = "fresh"  # published with this fingerprint: skipped
    NEW = "new"  # not in the store yet
    STALE = "stale"  # published under another fingerprint: recomputed (`reason` says why)
    RESUME = "resume"  # an interrupted build of this fingerprint: only its missing chunks run
    FORCED = "forced"  # --force / --from
    RESTORE = "restore"  # fresh, but retention dropped arrays a run needs: recomputed, same fingerprint
    DISABLED = "disabled"  # off in the configuration: its arrays are absent
    SKIPPED = "skipped"  # not selected by --only

    @property
    def runs(self) -> bool:
        return self not in (Status.FRESH, Status.DISABLED, Status.SKIPPED)


@dataclass
class StagePlan:
    stage: Stage
    params: Any
    fingerprint: str
    status: Status
    reason: str
    n_chunks: int
    todo: list[int] = field(default_factory=list)
    needs_fit: bool = False
    identity: dict = field(default_factory=dict)  # what the fingerprint hashes

    @property
    def runs(self) -> bool:
        return Status(self.status).runs

    @property
    def groups(self) -> list[str]:
        return sorted({SPECS[n].group for n in self.stage.writes + self.stage.optional_writes})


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


def digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def is_enabled(stage: Stage, config: Config) -> bool:
    params = config.params(stage.name)
    if getattr(params, "enabled", True) is False:
        return False
    return stage.enabled(config) if stage.enabled else True


def fit_context(index: SourceIndex) -> FitContext:
    start, stop = index.episode_bounds()
    return FitContext(
        episode_index=np.array([e.index for e in index.episodes], dtype=np.int64),
        episode_from=start,
        episode_to=stop,
        n_frames=index.n_frames,
    )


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
    """Decide, per stage, whether it is fresh, resumes, or (re)computes, and why.

    `retention` (default: the store's, see `effective_retention`) decides which dropped arrays come back.
    """
    stages = all_stages()
    names = [s.name for s in stages]
    for flag, value in (("--only", only), ("--from", from_stage)):
        if value is not None and value not in names:
            raise ConfigError(f"{flag} {value!r}: no such stage; stages: {', '.join(names)}")
    forced: set[str] = set()
    if from_stage:
        forced |= downstream_of(from_stage)
    if force:
        forced |= {only} if only else set(names)
    chunk = config.run.chunk_frames
    n_chunks = -(-index.n_frames // chunk)
    plans: dict[str, StagePlan] = {}
    for s in stages:
        params = config.params(s.name)
        if not is_enabled(s, config):
            plans[s.name] = StagePlan(
                s, params, "", Status.DISABLED, "disabled in the configuration", n_chunks
            )
            continue
        ups = sorted(producers(s))
        for u in ups:
            if plans[u].status == Status.DISABLED and any(
                r.startswith(_groups_prefix(plans[u])) for r in s.reads
            ):
                raise ConfigError(f"stage {s.name} needs {u}, which is disabled")
        up_fps = {u: plans[u].fingerprint for u in ups if plans[u].status != Status.DISABLED}
        identity = {
            "stage": s.name,
            "version": s.version,
            "code": code_identity(s.code_modules),
            "params": fingerprint_params(params),
            "upstream": up_fps,
        }
        if s.name == INGEST:
            identity["source"] = source.describe()
            # the reader's code defines what ingest stores as much as the stage's does
            identity["code"].update(
                code_identity(import_closure([type(source).__module__], "pipeline.sources"))
            )
            identity["chunk_frames"] = chunk
            identity["n_frames"] = index.n_frames
        fp = digest(identity)
        published = store.manifest(_primary_group(s))
        done = store.completed_chunks(s.name, fp)
        if s.name in forced:
            status, reason, done = Status.FORCED, "forced from the command line", set()
            store_fit_done = False
        elif published and published.get("fingerprint") == fp:
            plans[s.name] = StagePlan(s, params, fp, Status.FRESH, "up to date", n_chunks, identity=identity)
            continue
        else:
            store_fit_done = store.fit_done(s.name, fp)
            if done or store_fit_done:
                status, reason = Status.RESUME, f"{len(done)} of {n_chunks} chunks already done"
            elif published:
                status, reason = Status.STALE, _why_stale(published, identity, s)
            else:
                status, reason = Status.NEW, "not in the store yet"
        todo = [i for i in range(n_chunks) if i not in done]
        needs_fit = s.fit is not None and not store_fit_done
        plans[s.name] = StagePlan(s, params, fp, status, reason, n_chunks, todo, needs_fit, identity)
    if only:
        for name, p in plans.items():
            if name == only or not p.runs:
                continue
            if only in downstream_of(name):
                raise ConfigError(
                    f"--only {only}: upstream stage {name} is not up to date ({p.reason}); "
                    f"run without --only, or with --from {name}"
                )
            plans[name] = dataclasses.replace(
                p, status=Status.SKIPPED, reason="not selected (--only)", todo=[]
            )
    _plan_restores(plans, store, retention or effective_retention(None, store))
    return list(plans.values())


def effective_retention(asked: str | None, store: Store) -> str:
    """`run.retention` when given, else what the store was last built with, else "compact"."""
    return asked or store.attrs().get("retention") or DEFAULT_RETENTION


def _plan_restores(plans: dict[str, StagePlan], store: Store, retention: str) -> None:
    """Recompute fresh stages whose dropped arrays a running stage reads, or the retention now keeps.

    Walks downstream to upstream, so a restored stage's own inputs are restored in turn (frames for
    attend). A restore recomputes under the same fingerprint: what it publishes is what was dropped.
    """
    drop = RETENTION[retention]
    missing: dict[str, set[str]] = {}
    for name, p in plans.items():
        if p.status == Status.FRESH:
            missing[name] = {a for g in p.groups for a in store.missing_arrays(g)}

    def restore(p: StagePlan, why: str) -> None:
        if p.status != Status.FRESH:
            return
        s, fp = p.stage, p.fingerprint
        done = store.completed_chunks(s.name, fp)
        p.status, p.reason = Status.RESTORE, why
        p.todo = [i for i in range(p.n_chunks) if i not in done]
        p.needs_fit = s.fit is not None and not store.fit_done(s.name, fp)

    for name in reversed(list(plans)):
        p = plans[name]
        kept = sorted(missing.get(name, set()) - drop)
        if kept:
            restore(p, f"dropped arrays kept under retention {retention}: {', '.join(kept)}")
        if not p.runs:
            continue
        s = p.stage
        needed = set(s.reads) | set(s.optional_reads) | (set(s.fit_reads) if p.needs_fit else set())
        by_owner: dict[str, list[str]] = {}
        for r in sorted(needed):
            if r.startswith(SOURCE_PREFIX):
                continue
            owner = SPECS[r].stage
            if owner != name and r in missing.get(owner, ()):
                by_owner.setdefault(owner, []).append(r)
        for owner, arrays in by_owner.items():
            restore(plans[owner], f"{', '.join(arrays)} dropped by retention, needed by {name}")


def apply_retention(store: Store, plans: list[StagePlan], retention: str) -> list[tuple[str, int]]:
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
        if (store.manifest(_primary_group(p.stage)) or {}).get("fingerprint") == p.fingerprint
    }
    published = store.published_arrays()
    dropped = []
    for p in live:
        if p.stage.name not in current:
            continue
        names = []
        for a in sorted(n for n in published if n in drop and SPECS[n].stage == p.stage.name):
            readers = [q for q in live if a in (*q.stage.reads, *q.stage.optional_reads, *q.stage.fit_reads)]
            if all(q.stage.name in current for q in readers):
                names.append(a)
        for a in names:
            dropped.append((a, store.drop_arrays([a], retention)))
    return dropped


def _groups_prefix(p: StagePlan) -> tuple[str, ...]:
    return tuple(g + "/" for g in p.groups)


def _primary_group(stage: Stage) -> str:
    return SPECS[stage.writes[0]].group


def _why_stale(published: dict, identity: dict, stage: Stage) -> str:
    """Every reason the published build differs from this one: version, code, parameter, upstream, source."""
    reasons = []
    if published.get("version") != identity["version"]:
        reasons.append(f"code version {published.get('version')} -> {identity['version']}")
    old_code, new_code = published.get("code") or {}, identity.get("code") or {}
    if not old_code:
        reasons.append("built before code was fingerprinted")
    elif old_code != new_code:
        edited = sorted(m for m in {*old_code, *new_code} if old_code.get(m) != new_code.get(m))
        reasons.append("code changed: " + ", ".join(edited))
    old, new = published.get("params", {}), json.loads(json.dumps(identity["params"], default=str))
    changed = [f"{stage.name}.{k}: {old.get(k)!r} -> {new[k]!r}" for k in new if old.get(k) != new[k]]
    if changed:
        reasons.append("parameters changed: " + ", ".join(changed))
    if published.get("upstream") != identity["upstream"]:  # fingerprints: plain strings
        moved = [
            u for u in identity["upstream"] if published.get("upstream", {}).get(u) != identity["upstream"][u]
        ]
        reasons.append("upstream changed: " + ", ".join(moved))
    if "source" in identity and published.get("source") != identity["source"]:
        old_src = published.get("source") or {}
        keys = sorted(
            k for k in {*old_src, *identity["source"]} if old_src.get(k) != identity["source"].get(k)
        )
        reasons.append("source changed: " + ", ".join(keys))
    return "; ".join(reasons) or "fingerprint changed"


def describe_plan(plans: list[StagePlan]) -> str:
    lines = []
    for p in plans:
        extra = ", fit first" if p.needs_fit and p.runs else ""
        count = f"{len(p.todo)} of {p.n_chunks} chunks{extra}" if p.runs else "nothing to run"
        lines.append(f"{p.stage.name:<12} {p.status:<9} {count:<24} {p.reason}")
    return "\n".join(lines)


def run(
    config: Config,
    store_path: Path,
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
    check_scheduler(scheduler)
    store = Store(store_path)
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
    plans = plan(
        config, store, source, index, only=only, from_stage=from_stage, force=force, retention=retention
    )
    if dry_run:
        echo(describe_plan(plans))
        reports = [StageReport(p.stage.name, p.status, len(p.todo), 0, 0.0, p.reason) for p in plans]
        return RunReport(
            store.path, reports, time.perf_counter() - t0, index.skipped, index.dropped_frames, True
        )
    with StoreLock(store.work / "lock", f"store {store.path}"):
        try:
            seconds = _execute(config, store, source, index, plans, scheduler, progress)
        finally:
            # also after a failure or Ctrl-C: stages that did finish are swapped in, the rest resume later
            _publish(config, store, index, plans, retention)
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
        note = _summary(store, p) if p.runs else ""
        reports.append(
            StageReport(
                p.stage.name, status, len(p.todo), frames, seconds.get(p.stage.name, 0.0), p.reason, note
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
        reads = list(s.reads) + [
            r
            for r in s.optional_reads
            if not r.startswith(SOURCE_PREFIX) and by_name[SPECS[r].stage].status != Status.DISABLED
        ]
        chunk_inputs = tuple((r, location(r)[0]) for r in reads if not r.startswith(SOURCE_PREFIX))
        fit_key = None
        if s.fit is not None:
            fit_key = ("fit", s.name)
            if p.needs_fit:
                frames = np.unique(np.asarray(s.select_fit_frames(p.params, ctx), dtype=np.int64))
                if frames.size == 0 or frames.min() < 0 or frames.max() >= n:
                    raise ConfigError(f"stage {s.name}: fit selected no valid frames")
                fit_inputs = tuple((r, location(r)[0]) for r in s.fit_reads)
                deps = _upstream_keys(s.fit_reads, frames // chunk, location)
                job = FitJob(s.name, p.params, tuple(int(f) for f in frames), str(out_root), fit_inputs)
                graph[fit_key] = (run_fit, job, *deps)
                targets.append(fit_key)
                frames_per_key[fit_key] = (s.name, 0)
            else:
                fit_key = None
        first = None
        for i in p.todo:
            start, stop = i * chunk, min(n, (i + 1) * chunk)
            job = ChunkJob(
                stage=s.name,
                params=p.params,
                chunk=i,
                start=start,
                stop=stop,
                n_frames=n,
                chunk_frames=chunk,
                out_root=str(out_root),
                inputs=chunk_inputs,
                fit_root=str(out_root) if s.fit is not None else None,
                source=source if s.name == INGEST else None,
                create=first is None,
            )
            deps = _upstream_keys(reads, [i], location)
            if fit_key:
                deps.append(fit_key)
            if first is not None:
                deps.append(first)
            key = ("chunk", s.name, i)
            graph[key] = (run_chunk, job, *deps)
            targets.append(key)
            frames_per_key[key] = (s.name, stop - start)
            first = first or key
    if not targets:
        return {}
    totals = {p.stage.name: sum(min(chunk, n - i * chunk) for i in p.todo) for p in plans if p.runs}
    return execute_graph(graph, targets, frames_per_key, totals, scheduler, config.run.workers, progress)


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


def _write_episode_table(root: Path, index: SourceIndex) -> None:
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


def _published_state(store: Store, p: StagePlan) -> dict[str, Any]:
    manifest = store.manifest(_primary_group(p.stage)) or {}
    fp = manifest.get("fingerprint")
    return {"fingerprint": fp, "current": bool(fp) and fp == p.fingerprint, "status": p.status}


def _publish(
    config: Config, store: Store, index: SourceIndex, plans: list[StagePlan], retention: str
) -> None:
    """Swap in every stage whose build is complete; record the effective configuration."""
    for p in plans:
        if not p.runs:
            continue
        done = store.completed_chunks(p.stage.name, p.fingerprint)
        if len(done) < p.n_chunks or (
            p.stage.fit is not None and not store.fit_done(p.stage.name, p.fingerprint)
        ):
            continue
        manifest = {
            **p.identity,
            "fingerprint": p.fingerprint,
            "all_params": dataclasses.asdict(p.params),
            "chunks": p.n_chunks,
            "completed_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        store.publish(p.stage.name, p.fingerprint, p.groups, manifest)
    if not store.exists():
        return  # nothing finished on a new store: leave no empty store behind
    backbone = getattr(getattr(config.stage_params.get("attend"), "backbone", None), "name", None)
    store.set_root_attrs(
        schema_version=SCHEMA_VERSION,
        code_version=pipeline.__version__,
        dataset=config.dataset.name,
        backbone=backbone,
        chunk_frames=config.run.chunk_frames,
        retention=retention,
        n_frames=index.n_frames,
        config=config.to_dict(),
        stages={p.stage.name: _published_state(store, p) for p in plans},
        skipped=list(index.skipped),
        dropped_frames=index.dropped_frames,
        ground_truth_names={str(k): v for k, v in index.ground_truth_names.items()},
    )
