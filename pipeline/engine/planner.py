"""The planner: which stages and chunks a run executes, and why. A pure function of its inputs.

`plan(stages, config, published, source_identity, n_frames)` reads no files, no registry and
no Dask: the stages, the store's published state (`PublishedState`, read by the runner) and
the source's identity come in as values, so tests can plan toy stages on a hand-made state.

A stage's fingerprint hashes its name, version, code identity (pipeline/core/fingerprints.py),
result-defining parameters and the fingerprints of the stages it reads; ingest adds the
source's identity. An optional read the stage's parameters ignore (`Stage.uses_optional`) is not
a read: its stage is not upstream, so enabling or rebuilding it leaves this stage fresh. Equal to
the published one: fresh. Otherwise it resumes, recomputes or is new, and `reason` says what differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from pipeline.core.fingerprints import code_identity
from pipeline.core.stage import Stage
from pipeline.engine.config import Config, ConfigError, fingerprint_params
from schemas.specs import RETENTION

INGEST = "ingest"
SOURCE_PREFIX = "source/"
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


def group_of(array: str) -> str:
    return array.split("/", 1)[0]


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
        return sorted({group_of(n) for n in self.stage.writes + self.stage.optional_writes})


@dataclass(frozen=True)
class PublishedState:
    """What the planner needs to know of a store, as plain values.

    manifests: group -> the manifest its stage published (fingerprint, identity, arrays).
    chunks:    (stage, fingerprint prefix) -> chunk indices an unfinished build completed.
    fits:      (stage, fingerprint prefix) of unfinished builds whose fit is done.
    missing:   group -> arrays its stage published that are not on disk (dropped by retention).
    retention: the policy the store was last built with (None: never recorded).
    """

    manifests: dict[str, dict] = field(default_factory=dict)
    chunks: dict[tuple[str, str], frozenset[int]] = field(default_factory=dict)
    fits: frozenset[tuple[str, str]] = frozenset()
    missing: dict[str, frozenset[str]] = field(default_factory=dict)
    retention: str | None = None

    @staticmethod
    def key(stage: str, fingerprint: str) -> tuple[str, str]:
        return (stage, fingerprint[:16])

    def done(self, stage: str, fingerprint: str) -> set[int]:
        return set(self.chunks.get(self.key(stage, fingerprint), ()))

    def fit_done(self, stage: str, fingerprint: str) -> bool:
        return self.key(stage, fingerprint) in self.fits


def digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def is_enabled(stage: Stage, config: Config) -> bool:
    params = config.params(stage.name)
    if getattr(params, "enabled", True) is False:
        return False
    return stage.enabled(config) if stage.enabled else True


def retention_of(asked: str | None, published: PublishedState) -> str:
    """`run.retention` when given, else what the store was last built with, else "compact"."""
    return asked or published.retention or DEFAULT_RETENTION


# --- the stage graph, from the stages given (no registry) -------------------------------------------


def writers(stages: tuple[Stage, ...] | list[Stage]) -> dict[str, str]:
    """group -> the stage that writes it."""
    return {group_of(a): s.name for s in stages for a in s.writes + s.optional_writes}


def producers_of(stage: Stage, by_group: dict[str, str], params: Any = None) -> set[str]:
    """The stages `stage` reads from: under `params`, only those of the optional reads it uses
    (`Stage.inputs`); without, all it declares (the registry's order)."""
    groups = stage.upstream_groups if params is None else {group_of(r) for r in stage.inputs(params)}
    return {by_group[g] for g in groups if g in by_group} - {stage.name}


def downstream(name: str, stages: tuple[Stage, ...] | list[Stage], config: Config | None = None) -> set[str]:
    """`name` and every stage that depends on it, directly or not (stages in dependency order);
    with `config`, through the optional reads its parameters use only."""
    by_group = writers(stages)
    out = {name}
    for s in stages:
        if producers_of(s, by_group, config.params(s.name) if config else None) & out:
            out.add(s.name)
    return out


def needed_by(
    array: str, stages: tuple[Stage, ...] | list[Stage], config: Config | None = None
) -> dict[str, str]:
    """`arrays_needed`, each with the needed array whose computation reads it (`array`: itself), so
    a caller can say which stage needs an array."""
    by_array = {w: s for s in stages for w in s.writes + s.optional_writes}
    out: dict[str, str] = {}
    todo = [(array, array)]
    while todo:
        a, by = todo.pop()
        if a in out or a not in by_array:
            continue
        out[a] = by
        s = by_array[a]
        reads = s.reads
        if s.optional_changes is None or a in s.optional_changes:
            reads += s.optional_reads if config is None else s.optional_used(config.params(s.name))
        todo += [(r, a) for r in reads]
    return out


def arrays_needed(
    array: str, stages: tuple[Stage, ...] | list[Stage], config: Config | None = None
) -> set[str]:
    """`array` and every array among `stages`' writes it is computed from, directly or not.

    A stage's required reads are always needed; its optional reads only for the writes they change
    (`Stage.optional_changes`) and, with `config`, only those its parameters use
    (`Stage.uses_optional`). Online features use this to leave out stages that change nothing
    they return (the CRF, for the BC vectors).
    """
    return set(needed_by(array, stages, config))


# --- planning ------------------------------------------------------------------------------------------


def plan(
    stages: tuple[Stage, ...] | list[Stage],
    config: Config,
    published: PublishedState,
    source_identity: dict[str, Any],
    n_frames: int,
    *,
    only: str | None = None,
    from_stage: str | None = None,
    force: bool = False,
    retention: str | None = None,
) -> list[StagePlan]:
    """Decide, per stage (in dependency order), whether it is fresh, resumes, or (re)computes, and why.

    `source_identity` is what ingest's fingerprint holds of the source: {"source": ..., "code": ...}.
    `retention` (default: the store's) decides which dropped arrays come back.
    """
    names = [s.name for s in stages]
    for flag, value in (("--only", only), ("--from", from_stage)):
        if value is not None and value not in names:
            raise ConfigError(f"{flag} {value!r}: no such stage; stages: {', '.join(names)}")
    forced: set[str] = set()
    if from_stage:
        forced |= downstream(from_stage, stages, config)
    if force:
        forced |= {only} if only else set(names)
    by_group = writers(stages)
    chunk = config.run.chunk_frames
    n_chunks = -(-n_frames // chunk)
    plans: dict[str, StagePlan] = {}
    for s in stages:
        params = config.params(s.name)
        if not is_enabled(s, config):
            plans[s.name] = StagePlan(
                s, params, "", Status.DISABLED, "disabled in the configuration", n_chunks
            )
            continue
        ups = sorted(producers_of(s, by_group, params))
        for u in ups:
            if plans[u].status == Status.DISABLED and any(group_of(r) in plans[u].groups for r in s.reads):
                raise ConfigError(f"stage {s.name} needs {u}, which is disabled")
        identity = {
            "stage": s.name,
            "version": s.version,
            "code": code_identity(s.code_modules),
            "params": fingerprint_params(params),
            "upstream": {u: plans[u].fingerprint for u in ups if plans[u].status != Status.DISABLED},
        }
        if s.name == INGEST:
            identity["source"] = source_identity.get("source")
            # the reader's code defines what ingest stores as much as the stage's does
            identity["code"].update(source_identity.get("code") or {})
            identity["chunk_frames"] = chunk
            identity["n_frames"] = n_frames
        fp = digest(identity)
        manifest = published.manifests.get(group_of(s.writes[0]))
        done = published.done(s.name, fp)
        fit_done = published.fit_done(s.name, fp)
        behind = _groups_behind(manifest, fp, published)
        if s.name in forced:
            status, reason, done, fit_done = Status.FORCED, "forced from the command line", set(), False
        elif manifest and manifest.get("fingerprint") == fp and not behind:
            plans[s.name] = StagePlan(s, params, fp, Status.FRESH, "up to date", n_chunks, identity=identity)
            continue
        elif behind and len(done) == n_chunks:
            status, reason = Status.RESUME, f"publish interrupted: {', '.join(behind)} not swapped in yet"
        elif behind:
            status, reason = Status.STALE, f"partly published: {', '.join(behind)} hold another build"
        elif done or fit_done:
            status, reason = Status.RESUME, f"{len(done)} of {n_chunks} chunks already done"
        elif manifest:
            status, reason = Status.STALE, why_stale(manifest, identity, s)
        else:
            status, reason = Status.NEW, "not in the store yet"
        todo = [i for i in range(n_chunks) if i not in done]
        needs_fit = s.fit is not None and not fit_done
        plans[s.name] = StagePlan(s, params, fp, status, reason, n_chunks, todo, needs_fit, identity)
    if only:
        for name, p in plans.items():
            if name == only or not p.runs:
                continue
            if only in downstream(name, stages, config):
                raise ConfigError(
                    f"--only {only}: upstream stage {name} is not up to date ({p.reason}); "
                    f"run without --only, or with --from {name}"
                )
            plans[name] = dataclasses.replace(
                p, status=Status.SKIPPED, reason="not selected (--only)", todo=[]
            )
    _plan_restores(plans, published, retention_of(retention, published), only)
    return list(plans.values())


def _groups_behind(manifest: dict | None, fingerprint: str, published: PublishedState) -> list[str]:
    """Groups of a stage published with `fingerprint` that do not carry it (a publish cut short)."""
    if not manifest or manifest.get("fingerprint") != fingerprint:
        return []
    groups = sorted({group_of(a) for a in manifest.get("arrays", ())})
    return [g for g in groups if (published.manifests.get(g) or {}).get("fingerprint") != fingerprint]


def _plan_restores(
    plans: dict[str, StagePlan], published: PublishedState, retention: str, only: str | None = None
) -> None:
    """Recompute fresh stages whose dropped arrays a running stage reads, or the retention now keeps
    (the latter not under --only, which runs one stage and what it needs).

    Walks downstream to upstream, so a restored stage's own inputs are restored in turn (frames for
    attend). A restore recomputes under the same fingerprint: what it publishes is what was dropped.
    """
    drop = RETENTION[retention]
    owner = {a: p.stage.name for p in plans.values() for a in p.stage.writes + p.stage.optional_writes}
    missing: dict[str, set[str]] = {
        name: {a for g in p.groups for a in published.missing.get(g, ())}
        for name, p in plans.items()
        if p.status == Status.FRESH
    }

    def restore(p: StagePlan, why: str) -> None:
        if p.status != Status.FRESH:
            return
        s, fp = p.stage, p.fingerprint
        done = published.done(s.name, fp)
        p.status, p.reason = Status.RESTORE, why
        p.todo = [i for i in range(p.n_chunks) if i not in done]
        p.needs_fit = s.fit is not None and not published.fit_done(s.name, fp)

    for name in reversed(list(plans)):
        p = plans[name]
        kept = sorted(missing.get(name, set()) - drop) if only is None else []
        if kept:
            restore(p, f"dropped arrays kept under retention {retention}: {', '.join(kept)}")
        if not p.runs:
            continue
        s = p.stage
        needed = set(s.chunk_inputs(p.params)) | (set(s.fit_inputs(p.params)) if p.needs_fit else set())
        by_owner: dict[str, list[str]] = {}
        for r in sorted(needed):
            if r.startswith(SOURCE_PREFIX) or r not in owner:
                continue
            if owner[r] != name and r in missing.get(owner[r], ()):
                by_owner.setdefault(owner[r], []).append(r)
        for up, arrays in by_owner.items():
            restore(plans[up], f"{', '.join(arrays)} dropped by retention, needed by {name}")


def why_stale(published: dict, identity: dict, stage: Stage) -> str:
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
        old_src, new_src = published.get("source") or {}, identity["source"] or {}
        keys = sorted(k for k in {*old_src, *new_src} if old_src.get(k) != new_src.get(k))
        reasons.append("source changed: " + ", ".join(keys))
    return "; ".join(reasons) or "fingerprint changed"


def describe_plan(plans: list[StagePlan]) -> str:
    lines = []
    for p in plans:
        extra = ", fit first" if p.needs_fit and p.runs else ""
        count = f"{len(p.todo)} of {p.n_chunks} chunks{extra}" if p.runs else "nothing to run"
        lines.append(f"{p.stage.name:<12} {p.status:<9} {count:<24} {p.reason}")
    return "\n".join(lines)
