"""The store on Icechunk: a versioned zarr v3 repository on local disk, S3 or GCS.

    main                       published groups at their final paths (frames/, attend/, ...) and
                               the root attributes; moves only by a whole stage's publish commit
    build-<stage>-<fp16>       one stage being (re)built: forked from main's tip, its groups
                               deleted, then its chunks committed in batches (each commit's
                               metadata names the chunks it holds)

A stage's publish is one commit on its build branch (every group's manifest and the root
attributes at once), and `main` is then moved to it with a conditional reference update. So a
reader of `main`, or of any snapshot, never sees part of a stage. Resume state lives in the build
branch's commits, not in marker files: a re-run reads them and runs only the missing chunks.

Workers write through forked sessions (`Session.fork()`) and return them; the coordinator alone
merges and commits (`BuildCommitter`), in batches, so there is no commit per worker.
"""

from __future__ import annotations

import datetime
import itertools
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import icechunk
import numpy as np
import zarr

from pipeline.store import MANIFEST_ATTR, Store, StoreError
from pipeline.store.pins import Pins
from pipeline.store.writers import (
    Change,
    StoreConflictError,
    abandoned,
    changes_since,
    describe,
    first_overlap,
    merged_stages,
    overlap_message,
    writer,
)

icechunk.set_logs_filter(os.environ.get("ICECHUNK_LOG", "error"))  # its WARN lines are not ours to show

MAIN = "main"
BUILD_PREFIX = "build-"
COMMIT_EVERY = 32  # chunks merged per batch commit: a kill -9 loses at most this many (plus those in flight)
# ... or fewer, once this many seconds have passed since the last commit: with large chunks (1024
# frames, minutes of work each) a kill loses at most this much of the coordinator's finished work
COMMIT_SECONDS = 300.0
# chunks per manifest shard along frames: a batch commit rewrites the shards it touched, not every
# array's whole manifest (docs/scale.md: 65 instead of 189 bytes per chunk reference after 16 commits)
MANIFEST_SPLIT = 64

# The process that has used Icechunk here. Its I/O runtime (tokio's threads) does not survive fork():
# a forked child that touches the repository waits forever, so it gets an error instead.
_RUNTIME_PID: int | None = None

FORK_HINT = (
    "in a torch DataLoader pass multiprocessing_context='forkserver' (or 'spawn'), or num_workers=0, "
    "or give FeatureStore a cache_bytes that holds the arrays read (they are then read before the "
    "workers start); with multiprocessing, use a 'forkserver' or 'spawn' context"
)


def check_not_forked(location: str) -> None:
    """Refuse Icechunk in a process forked from one that had used it, which would hang, not fail."""
    global _RUNTIME_PID
    pid = os.getpid()
    if _RUNTIME_PID is not None and pid != _RUNTIME_PID:
        raise StoreError(
            f"store {location}: this process (pid {pid}) was forked from pid {_RUNTIME_PID} after that "
            f"one had opened an Icechunk store, and Icechunk's I/O threads do not survive fork(): "
            f"{FORK_HINT}"
        )
    _RUNTIME_PID = pid


def repository_config(split: int = MANIFEST_SPLIT) -> icechunk.RepositoryConfig | None:
    """A writer's repository settings: Icechunk's manifest splitting, one shard per `split` chunks
    along axis 0 (frames) of every array; None (one manifest an array) for split 0."""
    if not split:
        return None
    sizes = {icechunk.ManifestSplitCondition.AnyArray(): {icechunk.ManifestSplitDimCondition.Axis(0): split}}
    splitting = icechunk.ManifestSplittingConfig.from_dict(sizes)
    return icechunk.RepositoryConfig(manifest=icechunk.ManifestConfig(splitting=splitting))


# ---- where a repository lives ------------------------------------------------------------------


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes")


def split_url(location: str) -> tuple[str, str, str]:
    """("s3" | "gs", bucket, prefix) of an object-store URL; StoreError when it has no prefix."""
    scheme, _, rest = location.partition("://")
    bucket, _, prefix = rest.partition("/")
    prefix = prefix.strip("/")
    if not bucket or not prefix:
        raise StoreError(
            f"store {location}: give a bucket and a prefix, e.g. {scheme}://my-bucket/stores/name"
        )
    return scheme, bucket, prefix


def storage_for(location: str) -> icechunk.Storage:
    """The Icechunk storage of a `--store` value. Credentials come the ordinary way (environment
    variables, the standard config files); an S3-compatible endpoint from AWS_ENDPOINT_URL and
    plain http from AWS_ALLOW_HTTP=1."""
    check_not_forked(location)
    if "://" not in location:
        return icechunk.local_filesystem_storage(str(Path(location).resolve()))
    scheme, bucket, prefix = split_url(location)
    if scheme == "s3":
        endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None
        return icechunk.s3_storage(
            bucket=bucket,
            prefix=prefix,
            region=os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or None,
            endpoint_url=endpoint,
            allow_http=_env_flag("AWS_ALLOW_HTTP"),
            force_path_style=endpoint is not None,  # S3-compatible servers (MinIO, moto) serve paths
            from_env=True,
        )
    if scheme == "gs":
        return icechunk.gcs_storage(bucket=bucket, prefix=prefix, from_env=True)
    raise StoreError(
        f"store {location}: unknown scheme {scheme}://; use s3://, gs:// or a path ending in .icechunk"
    )


# ---- chunk lists in commit metadata ----------------------------------------------------------------


def encode_chunks(chunks: Iterable[int]) -> str:
    """ "0-15,17,20-21": chunk indices as ranges, so a batch's metadata stays small."""
    out: list[str] = []
    for c in sorted(set(int(c) for c in chunks)):
        if out and "-" in out[-1] and int(out[-1].split("-")[1]) == c - 1:
            out[-1] = f"{out[-1].split('-')[0]}-{c}"
        elif out and "-" not in out[-1] and int(out[-1]) == c - 1:
            out[-1] = f"{out[-1]}-{c}"
        else:
            out.append(str(c))
    return ",".join(out)


def decode_chunks(text: str) -> set[int]:
    out: set[int] = set()
    for part in filter(None, (text or "").split(",")):
        a, _, b = part.partition("-")
        out.update(range(int(a), int(b or a) + 1))
    return out


# ---- records -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Snapshot:
    """One commit of a store, as `soft log` lists it."""

    id: str
    written_at: datetime.datetime
    message: str
    metadata: dict[str, Any]

    @property
    def kind(self) -> str:
        return str(self.metadata.get("kind", ""))


@dataclass
class Build:
    """A stage's build branch and what its commits hold."""

    stage: str
    fingerprint: str
    branch: str
    base: str  # main's snapshot the branch was forked from
    done: set[int] = field(default_factory=set)
    fit_done: bool = False
    groups: frozenset[str] = frozenset()  # what it writes; () for builds begun before they were recorded
    inputs: frozenset[str] = frozenset()  # the groups its stage reads

    def resumable_on(self, repo: icechunk.Repository, tip: str) -> bool:
        """Whether the build can go on although main may have moved since it forked: no commit
        since touched what it writes or reads (another writer's unrelated stage, a run record)."""
        if self.base == tip:
            return True
        if not self.groups:
            return False
        changes = changes_since(repo, self.base)
        return changes is not None and first_overlap(changes, self.groups | self.inputs) is None


def build_branch(stage: str, fingerprint: str) -> str:
    return f"{BUILD_PREFIX}{stage}-{fingerprint[:16]}"


def _json(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


# ---- the read-only view ---------------------------------------------------------------------------


class VersionedStore(Store):
    """A store on Icechunk, read at one snapshot: `main`'s tip when opened, or the snapshot id or
    tag given. Everything `Store` offers reads through that snapshot, so a reader never sees a
    later publish."""

    versioned = True

    def __init__(self, location: Path | str, *, snapshot: str | None = None, tag: str | None = None):
        self.location = str(location)
        remote = "://" in self.location
        self.path = self.location if remote else Path(self.location)  # type: ignore[assignment]
        # the local-disk storage's commits are not safe under concurrency: a lock file beside it
        self.work = None if remote else Path(self.location).with_name(Path(self.location).name + ".soft")
        if snapshot and tag:
            raise StoreError(f"store {self.location}: pin a snapshot or a tag, not both")
        self._pin = {"snapshot_id": snapshot} if snapshot else {"tag": tag} if tag else None
        self._repo: icechunk.Repository | None = None
        self._session: icechunk.Session | None = None

    def __getstate__(self) -> dict:
        """Picklable for DataLoader workers: each process reopens the repository at the same snapshot."""
        state = self.__dict__.copy()
        if self._session is not None:
            state["_pin"] = {"snapshot_id": self._session.snapshot_id}
        state["_repo"] = state["_session"] = None
        return state

    def _config(self) -> icechunk.RepositoryConfig | None:
        """Settings the repository is opened with (a reader takes what is stored)."""
        return None

    def repository(self) -> icechunk.Repository | None:
        check_not_forked(self.location)
        if self._repo is None:
            storage = storage_for(self.location)
            if not icechunk.Repository.exists(storage):
                return None
            self._repo = icechunk.Repository.open(storage, config=self._config())
        return self._repo

    def session(self) -> icechunk.Session | None:
        """The read-only session this view reads (None: no repository there yet)."""
        check_not_forked(self.location)
        if self._session is None:
            repo = self.repository()
            if repo is None:
                return None
            try:
                self._session = repo.readonly_session(**(self._pin or {"branch": MAIN}))
            except icechunk.IcechunkError as e:
                what = ", ".join(f"{k.replace('_id', '')} {v}" for k, v in (self._pin or {}).items())
                raise StoreError(f"store {self.location}: no {what or 'branch main'} ({e})") from None
        return self._session

    @property
    def snapshot_id(self) -> str | None:
        s = self.session()
        return s.snapshot_id if s is not None else None

    def pin(self) -> Pins:
        """Nothing to check: the snapshot this view reads is the pin."""
        return Pins(self.location)

    # ---- what Store reads, through the snapshot --------------------------------------------
    def root_group(self) -> zarr.Group:
        s = self.session()
        if s is None:
            raise StoreError(f"store {self.location}: no Icechunk repository there")
        return zarr.open_group(s.store, mode="r", zarr_format=3)

    def exists(self) -> bool:
        """A repository with a root group at the snapshot read (an unknown pin raises)."""
        if self.session() is None:
            return False
        try:
            self.root_group()
        except (FileNotFoundError, zarr.errors.GroupNotFoundError):
            return False
        return True

    def has_node(self, name: str) -> bool:
        return self.exists() and name in self.root_group()

    def manifest(self, group: str) -> dict[str, Any] | None:
        if not self.exists():
            return None
        root = self.root_group()
        if group not in root or not isinstance(root[group], zarr.Group):
            return None
        return _json(dict(root[group].attrs).get(MANIFEST_ATTR) or {}) or None

    def node_bytes(self, name: str) -> int:
        """Bytes of the chunks and metadata under a group or array at the snapshot read, as
        Icechunk's manifests record them: no chunk is read (0.3 s for 50,000 chunks on local disk).
        Chunks only older snapshots hold (`soft gc` reclaims them) and the manifests and snapshot
        files themselves are not counted. 0 when absent."""
        if not self.has_node(name):
            return 0
        from zarr.core.sync import sync

        try:
            return int(sync(self.session().store.getsize_prefix(name)))
        except icechunk.IcechunkError as e:
            raise StoreError(f"store {self.location}: cannot size {name}: {str(e).splitlines()[0]}") from None

    # ---- history ------------------------------------------------------------------------------
    def log(self, branch: str = MAIN) -> list[Snapshot]:
        """Every snapshot of `branch`, newest first."""
        repo = self.repository()
        if repo is None:
            raise StoreError(f"store {self.location}: no Icechunk repository there")
        return [
            Snapshot(s.id, s.written_at, s.message, dict(s.metadata)) for s in repo.ancestry(branch=branch)
        ]

    def unfinished_builds(self) -> dict[tuple[str, str], tuple[frozenset[int], bool]]:
        """(stage, fingerprint prefix) -> (chunks committed, fit done) of every build branch that
        can go on: forked from main's tip, or from an older main whose later commits touched none
        of its groups; any other build is stale and starts over."""
        repo = self.repository()
        if repo is None:
            return {}
        out = {}
        tip = repo.lookup_branch(MAIN)
        for branch in sorted(b for b in repo.list_branches() if b.startswith(BUILD_PREFIX)):
            build = _read_build(repo, branch)
            if build is not None and build.resumable_on(repo, tip):
                out[(build.stage, build.fingerprint[:16])] = (frozenset(build.done), build.fit_done)
        return out


def _read_build(repo: icechunk.Repository, branch: str) -> Build | None:
    """A build branch's state from its commits since the one that began it."""
    done: set[int] = set()
    fit = False
    for s in repo.ancestry(branch=branch):
        m = dict(s.metadata)
        if m.get("kind") == "chunks":
            done |= decode_chunks(m.get("chunks", ""))
            fit = fit or bool(m.get("fit"))
        elif m.get("kind") == "begin":
            groups, inputs = (frozenset(m.get(k) or ()) for k in ("groups", "inputs"))
            return Build(m["stage"], m["fingerprint"], branch, m["base"], done, fit, groups, inputs)
    return None


# ---- the writer ----------------------------------------------------------------------------------------


class VersionedWriter(VersionedStore):
    """The runner's writer of an Icechunk store: build branches, batch commits, publish commits,
    root attributes and retention, each a commit; reads always see main's tip."""

    def _config(self) -> icechunk.RepositoryConfig | None:
        return repository_config()

    def repository(self, create: bool = False) -> icechunk.Repository | None:
        if self._repo is None and create:
            self._repo = icechunk.Repository.open_or_create(storage_for(self.location), config=self._config())
        return super().repository()

    def refresh(self) -> None:
        """Read main's tip again (after this writer moved it)."""
        self._session = None

    def _main_tip(self) -> str:
        return self.repository(create=True).lookup_branch(MAIN)

    def _commit_on_main(
        self,
        message: str,
        metadata: dict,
        change: Callable[[zarr.Group, list[Change]], None],
        attempts: int = 5,
    ) -> str:
        """One commit on main's tip. `change` gets the root and main's commits since this view read
        it (other writers'); when another writer moves main before the commit lands, it is made
        again on the new tip."""
        repo = self.repository(create=True)
        seen = self.snapshot_id if self.exists() else None
        for _ in range(attempts):
            s = repo.writable_session(MAIN)
            others = (changes_since(repo, seen) if seen else None) or []
            change(zarr.open_group(s.store, mode="a", zarr_format=3), others)
            try:
                sid = s.commit(message, metadata=_json({**metadata, "writer": writer()}), allow_empty=True)
            except icechunk.ConflictError:
                continue
            self.refresh()
            return sid
        raise StoreConflictError(f"store {self.location}: main moved {attempts} times under `{message}`")

    def set_root_attrs(self, **attrs: Any) -> None:
        """Record the run on main, as one commit, when it changed anything. A stage another writer
        published since this run read main keeps that writer's entry."""
        new = _json(attrs)
        if self.exists() and _settled(self.attrs()) == _settled({**self.attrs(), **new}):
            return  # a fresh re-run changes nothing worth a commit

        def update(root: zarr.Group, others: list[Change]) -> None:
            if "stages" not in new:
                root.update_attributes(new)
                return
            theirs = {c.meta.get("stage") for c in others if c.meta.get("kind") == "publish"}
            mine = set(new["stages"]) - theirs
            stages = merged_stages(new["stages"], root.attrs.get("stages"), mine)
            root.update_attributes({**new, "stages": stages})

        self._commit_on_main("record the run", {"kind": "run", "time": _now()}, update)

    def drop_arrays(self, names: Iterable[str], retention: str) -> dict[str, int]:
        """Delete arrays from main (retention), one commit; older snapshots keep them until their
        chunks are garbage-collected. Returns the bytes each array held."""
        names = sorted(names)
        freed: dict[str, int] = {}

        def drop(root: zarr.Group, others: list[Change]) -> None:
            # a group another writer republished since this run planned holds its arrays, not ours
            theirs = set().union(*(c.groups or set() for c in others))
            by_group: dict[str, list[str]] = {}
            for n in (n for n in names if n.split("/", 1)[0] not in theirs):
                by_group.setdefault(n.split("/", 1)[0], []).append(n)
            for g, arrays in by_group.items():
                manifest = dict(root[g].attrs.get(MANIFEST_ATTR) or {})
                manifest["dropped"] = sorted(set(manifest.get("dropped", [])) | set(arrays))
                manifest["retention"] = retention
                root[g].attrs[MANIFEST_ATTR] = manifest
                for n in arrays:
                    if n in root:
                        freed[n] = int(root[n].nbytes_stored())
                        del root[n]

        self._commit_on_main(
            f"retention {retention}", {"kind": "retention", "arrays": names, "time": _now()}, drop
        )
        return freed

    # ---- builds ---------------------------------------------------------------------------------
    def begin_build(
        self,
        stage: str,
        fingerprint: str,
        groups: Iterable[str],
        restart: bool = False,
        inputs: Iterable[str] = (),
    ) -> Build:
        """The stage's build branch: resumed when it can go on (`Build.resumable_on`), else (re)made
        from main's tip with the stage's groups deleted. Abandoned builds of other fingerprints go;
        one another live writer is still committing to stays."""
        repo = self.repository(create=True)
        branch = build_branch(stage, fingerprint)
        groups, inputs = frozenset(groups), frozenset(inputs) - frozenset(groups)
        tip = self._main_tip()
        for b in repo.list_branches():
            others = b.startswith(f"{BUILD_PREFIX}{stage}-") and b != branch
            if others and abandoned(next(iter(repo.ancestry(branch=b)))):
                repo.delete_branch(b)
        build = _read_build(repo, branch) if branch in repo.list_branches() else None
        if build is not None and not restart and build.resumable_on(repo, tip):
            # a publish commit whose move of main was cut short: the new publish replaces it, so
            # main's history holds one publish of the stage
            top, parent = itertools.islice(repo.ancestry(branch=branch), 2)
            if dict(top.metadata).get("kind") == "publish":
                repo.reset_branch(branch, parent.id, from_snapshot_id=top.id)
            return build
        if branch in repo.list_branches():
            repo.delete_branch(branch)
        repo.create_branch(branch, tip)
        s = repo.writable_session(branch)
        root = zarr.open_group(s.store, mode="a", zarr_format=3)
        for g in groups:
            if g in root:
                del root[g]
        meta = {"kind": "begin", "stage": stage, "fingerprint": fingerprint, "base": tip}
        meta.update(groups=sorted(groups), inputs=sorted(inputs))
        build = Build(stage, fingerprint, branch, tip, groups=groups, inputs=inputs)
        _commit_build(repo, s, build, f"begin {stage}", meta)
        return build

    def write_build(self, build: Build, write: Callable[[icechunk.Session], None], message: str) -> None:
        """One commit of what the coordinator itself writes into a build (the episode table)."""
        repo = self.repository(create=True)
        s = repo.writable_session(build.branch)
        write(s)
        _commit_build(repo, s, build, message, {"kind": "prepare", "stage": build.stage})

    def committer(
        self, build: Build, every: int | None = None, seconds: float | None = None
    ) -> BuildCommitter:
        return BuildCommitter(
            self.repository(create=True),
            build,
            COMMIT_EVERY if every is None else every,
            COMMIT_SECONDS if seconds is None else seconds,
        )

    def publish_build(
        self, build: Build, manifest: dict[str, Any], groups: Iterable[str], root_attrs: dict
    ) -> str:
        """One commit holding every group of the stage (each with its manifest) and the root
        attributes; then main moves to it, only if main is still where the build began. When
        another writer moved main meanwhile, the build is rebased (`_rebase_publish`)."""
        repo = self.repository(create=True)
        s = repo.writable_session(build.branch)
        root = zarr.open_group(s.store, mode="a", zarr_format=3)
        built = [g for g in groups if g in root]
        manifest = {
            **_json(manifest),
            "arrays": sorted(f"{g}/{a}" for g in built for a, _ in root[g].arrays()),
        }
        for g in built:
            root[g].attrs[MANIFEST_ATTR] = manifest
        root.update_attributes(_json(root_attrs))
        meta = {
            "kind": "publish",
            "stage": build.stage,
            "fingerprint": build.fingerprint,
            "params": manifest.get("params", {}),
            "groups": built,
            "chunks": manifest.get("chunks"),
        }
        sid = _commit_build(repo, s, build, f"publish {build.stage}", meta)
        try:
            repo.reset_branch(MAIN, sid, from_snapshot_id=build.base)
        except icechunk.ConflictError:
            sid = self._rebase_publish(build, sid, built, root_attrs, meta)
        repo.delete_branch(build.branch)
        self.refresh()
        return sid

    def _rebase_publish(
        self, build: Build, sid: str, built: list[str], root_attrs: dict, meta: dict, attempts: int = 5
    ) -> str:
        """Main moved while the build ran. When no commit since it forked touched what the build
        wrote or read, one commit on main's tip holds the build's groups, copied from its publish
        snapshot (reads and writes, no recompute), and the root attributes merged; otherwise the
        publish is refused, naming the other writer. The build branch stays on refusal."""
        repo = self.repository(create=True)
        src = zarr.open_group(repo.readonly_session(snapshot_id=sid).store, mode="r", zarr_format=3)
        keep = f"; its build stays on branch {build.branch}"
        for _ in range(attempts):
            changes = changes_since(repo, build.base)
            if changes is None:
                raise StoreConflictError(
                    f"store {self.location}: main was reset past the snapshot {build.stage}'s build "
                    f"began from ({build.base[:12]}){keep}; run `soft features` again"
                )
            hit = first_overlap(changes, set(built) | build.inputs)
            if hit is not None:
                raise StoreConflictError(overlap_message(self.location, build.stage, *hit, set(built)) + keep)
            s = repo.writable_session(MAIN)
            root = zarr.open_group(s.store, mode="a", zarr_format=3)
            for g in built:
                if g in root:
                    del root[g]
                copy_hierarchy(src[g], root.require_group(g))
            stages = merged_stages(root_attrs.get("stages"), root.attrs.get("stages"), [build.stage])
            root.update_attributes({**_json(root_attrs), "stages": _json(stages)})
            rebased = {"from": sid, "onto": s.snapshot_id, "over": [c.snapshot for c in changes]}
            try:
                return s.commit(
                    f"publish {build.stage} (rebased)",
                    metadata=_json({**meta, "rebased": rebased, "time": _now(), "writer": writer()}),
                )
            except icechunk.ConflictError:
                continue  # main moved again while the groups were copied: check and copy once more
        raise StoreConflictError(
            f"store {self.location}: main moved {attempts} times while {build.stage} was rebased onto it{keep}"
        )


class BuildCommitter:
    """The coordinator's side of a batch of chunk tasks: hands out forks, merges the forks the
    tasks return, and commits every `every` chunks, or sooner when `seconds` have passed since the
    last commit, with metadata naming them."""

    def __init__(self, repo: icechunk.Repository, build: Build, every: int, seconds: float = COMMIT_SECONDS):
        self.repo, self.build, self.every, self.seconds = repo, build, max(1, every), seconds
        self.last = time.monotonic()
        self.session = repo.writable_session(build.branch)
        self.pending: list[int] = []
        self.pending_fit = False
        self.commits: list[str] = []

    def fork(self) -> icechunk.session.ForkSession:
        return self.session.fork()

    def add(self, chunk: int | str, fork: icechunk.session.ForkSession) -> None:
        self.session.merge(fork)
        if chunk == "fit":
            self.pending_fit = True
            self.flush()  # chunk tasks read the fit state: it is committed before they fork
        else:
            self.pending.append(int(chunk))
            if len(self.pending) >= self.every or time.monotonic() - self.last >= self.seconds:
                self.flush()

    def flush(self) -> None:
        if not (self.pending or self.pending_fit):
            return
        b = self.build
        meta = {"kind": "chunks", "stage": b.stage, "fingerprint": b.fingerprint}
        meta.update(chunks=encode_chunks(self.pending), fit=self.pending_fit)
        message = f"{b.stage}: {len(self.pending)} chunks"
        self.commits.append(_commit_build(self.repo, self.session, b, message, meta))
        b.done |= set(self.pending)
        b.fit_done = b.fit_done or self.pending_fit
        self.pending, self.pending_fit = [], False
        self.last = time.monotonic()
        self.session = self.repo.writable_session(b.branch)


def _commit_build(
    repo: icechunk.Repository, session: icechunk.Session, build: Build, message: str, meta: dict
) -> str:
    """A commit on a build branch, naming its writer; another writer's commit on the same branch
    (two runs building the same stage with the same parameters) stops this one with its name."""
    try:
        return session.commit(
            message, metadata=_json({**meta, "time": _now(), "writer": writer()}), allow_empty=True
        )
    except icechunk.ConflictError:
        top = dict(next(iter(repo.ancestry(branch=build.branch))).metadata)
        raise StoreConflictError(
            f"build branch {build.branch}: {describe(top)} committed to it while this run built "
            f"{build.stage} (two runs building the same stage with the same parameters); this run "
            f"stops and that one goes on"
        ) from None


def _settled(attrs: dict) -> dict:
    """Root attributes without each stage's last-run status ("new" one run, "fresh" the next)."""
    stages = {k: {**v, "status": None} for k, v in (attrs.get("stages") or {}).items() if isinstance(v, dict)}
    return {**attrs, "stages": stages}


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


# ---- reclaiming space ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reclaimed:
    expired: int  # snapshots dropped from history
    chunks: int
    bytes: int


def reclaim(location: str, keep: datetime.timedelta) -> Reclaimed:
    """Expire the snapshots written more than `keep` ago and delete what no kept snapshot, branch
    or tag reaches (Icechunk's expire_snapshots + garbage_collect). Retention drops and rebuilt
    stages only leave main's tip; their chunks stay on disk until this runs. main's tip, tags and
    unfinished builds are kept; a reader pinned to an expired snapshot id loses it (tag what a
    training run must keep)."""
    store = VersionedWriter(location)
    repo = store.repository()
    if repo is None:
        raise StoreError(f"store {location}: no Icechunk repository there")
    cutoff = datetime.datetime.now(datetime.UTC) - keep
    with store.lock():
        expired = repo.expire_snapshots(cutoff)
        gc = repo.garbage_collect(cutoff)
    return Reclaimed(len(expired), int(gc.chunks_deleted), int(gc.bytes_deleted))


# ---- tags and export ------------------------------------------------------------------------------------


def tag_snapshot(location: str, name: str, snapshot: str | None = None) -> str:
    """Tag `snapshot` (default: main's tip) as `name`; returns the snapshot id."""
    store = VersionedStore(location)
    repo = store.repository()
    if repo is None:
        raise StoreError(f"store {location}: no Icechunk repository there")
    sid = snapshot or repo.lookup_branch(MAIN)
    try:
        repo.create_tag(name, sid)
    except icechunk.IcechunkError as e:
        raise StoreError(
            f"store {location}: cannot tag {sid} as {name!r}: {str(e).splitlines()[0]}"
        ) from None
    return sid


def _members(group: zarr.Group) -> Iterator[tuple[str, Any]]:
    yield from sorted(group.members(max_depth=None), key=lambda kv: kv[0])


def copy_hierarchy(src: zarr.Group, dst: zarr.Group) -> int:
    """Every group and array of `src` into `dst` with the same paths, codecs, chunks, dimension
    names and attributes, one chunk row at a time (a whole array never sits in memory); the
    number of arrays copied. Export and import both go through it, so the two layouts match."""
    dst.update_attributes(dict(src.attrs))
    arrays = 0
    for name, node in _members(src):
        if isinstance(node, zarr.Group):
            dst.require_group(name).update_attributes(dict(node.attrs))
            continue
        a = dst.create_array(
            name,
            shape=node.shape,
            chunks=node.chunks,
            dtype=node.dtype,
            compressors=node.compressors or None,
            filters=node.filters or None,
            fill_value=node.fill_value,
            dimension_names=node.metadata.dimension_names,
            attributes=dict(node.attrs),
        )
        arrays += 1
        step = max(1, node.chunks[0]) if node.ndim else 1
        if node.ndim == 0 or node.shape[0] == 0:
            a[...] = node[...]
            continue
        for start in range(0, node.shape[0], step):
            a[start : start + step] = np.asarray(node[start : start + step])
    return arrays


def export_zarr(
    location: str,
    out: Path | str,
    *,
    snapshot: str | None = None,
    tag: str | None = None,
    overwrite: bool = False,
) -> tuple[Path, str]:
    """Write the store at one snapshot as a plain zarr v3 directory with the same paths, codecs,
    chunks and attributes (so `Store`, the loader and `soft info` read it). Written next to `out`
    and renamed into place: an export that fails leaves an earlier `out` as it was."""
    src = VersionedStore(location, snapshot=snapshot, tag=tag)
    if not src.exists():
        raise StoreError(f"store {location}: no published feature store there")
    out = Path(out)
    if out.exists() and not overwrite:
        raise StoreError(f"{out} exists; pass --overwrite to replace it")
    tmp = out.with_name(f".{out.name}.export-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    copy_hierarchy(src.root_group(), zarr.open_group(str(tmp), mode="w", zarr_format=3))
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)
    return out, src.snapshot_id or ""


def import_zarr(source: Path | str, location: str) -> str:
    """Convert a store in the directory layout into an Icechunk store at `location`, as one commit
    on main (kind "import"): every group, array, manifest and root attribute as it is, so the next
    `soft features` on it finds every stage current. The directory is only read. Unfinished builds
    and resume markers are not carried over. Returns the snapshot id."""
    src = Store(source)
    if not src.exists():
        raise StoreError(f"{source}: no feature store there (a zarr directory with a zarr.json)")
    src.check_schema()
    dst = VersionedWriter(location)
    repo = dst.repository(create=True)
    if dst.exists():
        raise StoreError(
            f"store {location}: already holds a feature store (snapshot {dst.snapshot_id}); "
            "import into a new location"
        )
    with dst.lock():
        session = repo.writable_session(MAIN)
        arrays = copy_hierarchy(src.root_group(), zarr.open_group(session.store, mode="a", zarr_format=3))
        meta = {"kind": "import", "source": str(Path(source).resolve()), "arrays": arrays, "time": _now()}
        sid = session.commit(f"import {Path(source).name}", metadata=meta)
    dst.refresh()
    return sid
