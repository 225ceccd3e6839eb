"""The runner on an Icechunk store (a local .icechunk repository, and S3 on moto's server): the same
arrays as the directory layout, one commit per publish, pinned readers, resume from batch commits,
`soft log` and `soft export-zarr`."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from fixtures_data import FAST_STORE, build_store, build_tiny

import pipeline.store.versioned as versioned
from pipeline.cli import main
from pipeline.consumers.loader import FeatureStore
from pipeline.store import open_root, open_store
from pipeline.store.versioned import VersionedStore

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def every_array(root: zarr.Group) -> dict[str, np.ndarray]:
    """Every array of a hierarchy (fit state included), by path."""
    return {
        name: np.asarray(node[...])
        for name, node in root.members(max_depth=None)
        if isinstance(node, zarr.Array)
    }


def assert_same_store(got: zarr.Group, want: zarr.Group) -> None:
    a, b = every_array(got), every_array(want)
    assert set(a) == set(b), set(a) ^ set(b)
    for name in b:
        assert a[name].dtype == b[name].dtype, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    for group in {n.split("/")[0] for n in b}:
        fp = (dict(want[group].attrs).get("soft_manifest") or {}).get("fingerprint")
        assert (dict(got[group].attrs).get("soft_manifest") or {}).get("fingerprint") == fp, group


@pytest.fixture(scope="module")
def tiny_icechunk(tmp_path_factory, tiny_lerobot):
    """`tiny_lerobot` built into a local Icechunk store with FAST_STORE settings. Read it only."""
    return build_tiny(tmp_path_factory, tiny_lerobot, "tiny.icechunk")


def test_a_local_icechunk_store_equals_the_directory_layout(tiny_icechunk, tiny_store):
    path, _ = tiny_icechunk
    store = VersionedStore(path)
    assert_same_store(store.root_group(), open_root(tiny_store))
    assert store.current_stages() == open_store(tiny_store).current_stages()
    fs = FeatureStore(path)
    assert fs.snapshot_id == store.snapshot_id
    np.testing.assert_array_equal(fs.array("soft"), FeatureStore(tiny_store).array("soft"))


def test_each_stage_publishes_one_commit_holding_all_its_groups(tiny_icechunk):
    path, report = tiny_icechunk
    store = VersionedStore(path)
    log = store.log()
    publishes = [s for s in log if s.kind == "publish"]
    ran = [r.stage for r in report.stages if r.status != "disabled"]
    assert sorted(s.metadata["stage"] for s in publishes) == sorted(ran)
    assert report.published == {s.metadata["stage"]: s.id for s in publishes}
    assert report.snapshot == log[0].id
    for s in publishes:
        stage, fp = s.metadata["stage"], s.metadata["fingerprint"]
        groups = s.metadata["groups"]
        assert groups and s.metadata["params"] is not None and s.metadata["time"]
        at = VersionedStore(path, snapshot=s.id)
        before = VersionedStore(path, snapshot=log[log.index(s) + 1].id)
        # at the publish every group carries the stage's fingerprint; just before it, none did
        assert {(at.manifest(g) or {}).get("fingerprint") for g in groups} == {fp}, stage
        assert all((before.manifest(g) or {}).get("fingerprint") != fp for g in groups), stage
        assert stage in at.current_stages() and stage not in (before.current_stages() or set())
    # main moved only by publishes and the records after them: no batch commit is on main itself
    main_kinds = [s.kind for s in log]
    first_publish = main_kinds.index("publish")
    assert set(main_kinds[:first_publish]) <= {"retention", "run"}


def test_a_fresh_rerun_runs_nothing_and_commits_nothing(registry, tmp_path, tiny_icechunk):
    import shutil

    path = tmp_path / "copy.icechunk"
    shutil.copytree(tiny_icechunk[0], path)
    before = VersionedStore(path).snapshot_id
    report = build_store("tiny", path)
    assert sum(r.chunks_run for r in report.stages) == 0
    assert VersionedStore(path).snapshot_id == before == report.snapshot


def test_a_pinned_reader_sees_the_same_arrays_after_a_later_publish(
    registry, tmp_path, tiny_icechunk, capsys
):
    import shutil

    path = tmp_path / "copy.icechunk"
    shutil.copytree(tiny_icechunk[0], path)
    assert main(["tag", str(path), "trained-on"]) == 0
    pinned_id = VersionedStore(path).snapshot_id
    pinned = FeatureStore(path, snapshot=pinned_id)
    tagged = FeatureStore(path, tag="trained-on")
    slots, soft = pinned.array("describe/slots"), pinned.array("soft")
    assert slots.shape[1] == 8
    report = build_store("tiny", path, ["describe.max_slots=4"])
    # describe reads attend/feats, which retention dropped: attend comes back under its fingerprint
    assert report.status("describe") == "recomputed" and report.status("ingest") == "fresh"
    assert report.snapshot != pinned_id
    for fs in (pinned, tagged, FeatureStore(path, snapshot=pinned_id)):
        np.testing.assert_array_equal(fs.array("describe/slots"), slots)
        np.testing.assert_array_equal(fs.array("soft"), soft)
    now = FeatureStore(path)
    assert now.snapshot_id == report.snapshot and now.array("describe/slots").shape[1] == 4
    # soft log lists the new publishes with their parameters, newest first
    capsys.readouterr()
    assert main(["log", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    describe = [line for line in out if " publish " in line and " describe " in line]
    assert len(describe) == 2 and '"max_slots": 4' in describe[0] and '"max_slots": 8' in describe[1]
    fp = VersionedStore(path).manifest("describe")["fingerprint"]
    assert fp[:16] in describe[0]


class Killed(BaseException):
    """Stands for kill -9 right after a batch commit: nothing after it runs, no handler catches it."""


def test_an_interrupted_stage_resumes_from_its_batch_commits(registry, tmp_path, tiny_icechunk, monkeypatch):
    path = tmp_path / "s.icechunk"
    monkeypatch.setattr(versioned, "COMMIT_EVERY", 1)
    real_flush = versioned.BuildCommitter.flush
    attend_commits = []

    def flush_then_die(self):
        n = len(self.commits)
        real_flush(self)
        if self.build.stage == "attend" and len(self.commits) > n:
            attend_commits.append(self.commits[-1])
            if len(attend_commits) == 3:
                raise Killed("killed after attend's third batch commit")

    with monkeypatch.context() as mp, pytest.raises(Killed):
        mp.setattr(versioned.BuildCommitter, "flush", flush_then_die)
        build_store("tiny", path, ["run.workers=1"])
    store = VersionedStore(path)
    assert "ingest" in store.current_stages() and "attend" not in store.current_stages()
    (key,) = [k for k in store.unfinished_builds() if k[0] == "attend"]
    done, _ = store.unfinished_builds()[key]
    assert len(done) == 3
    report = build_store("tiny", path)
    assert (report.status("ingest"), report.chunks_run("ingest")) == ("fresh", 0)
    assert (report.status("attend"), report.chunks_run("attend")) == ("resumed", 5 - len(done))
    assert_same_store(VersionedStore(path).root_group(), VersionedStore(tiny_icechunk[0]).root_group())
    assert VersionedStore(path).unfinished_builds() == {}


def test_a_held_lock_refuses_a_second_run_on_a_local_icechunk_store_and_keeps_it(
    registry, tmp_path, tiny_icechunk
):
    """Local-disk Icechunk commits are not safe under concurrency, so a local repository takes the
    runner's lock file as a directory store does: a second run is refused, naming the holder, and
    main keeps its snapshot and arrays."""
    import json
    import os
    import shutil
    import socket
    import time

    from pipeline.store.lock import LockError

    path = tmp_path / "s.icechunk"
    shutil.copytree(tiny_icechunk[0], path)
    before = VersionedStore(path).snapshot_id
    work = VersionedStore(path).work
    work.mkdir(parents=True, exist_ok=True)
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
    (work / "lock").write_text(json.dumps(holder))
    with pytest.raises(LockError, match=f"pid {os.getpid()}"):
        build_store("tiny", path, ["ingest.size=16"])
    after = VersionedStore(path)
    assert after.snapshot_id == before
    assert_same_store(after.root_group(), VersionedStore(tiny_icechunk[0]).root_group())


def test_a_failing_stage_keeps_the_earlier_snapshot_and_the_stages_that_finished(
    registry, tmp_path, tiny_icechunk
):
    """background's fit fails on these 16 px gradient images (no background patches). On an Icechunk
    store the stages that finished are published, the failing one is not, the snapshot from before
    the run still reads every earlier array, and a re-run reuses what was published."""
    import shutil

    from pipeline.engine.tasks import StageError

    path = tmp_path / "s.icechunk"
    shutil.copytree(tiny_icechunk[0], path)
    before = VersionedStore(path).snapshot_id
    with pytest.raises(StageError, match="background failed fitting"):
        build_store("tiny", path, ["background.enabled=true", "ingest.size=16"])
    assert "background" not in VersionedStore(path).current_stages()
    assert_same_store(
        VersionedStore(path, snapshot=before).root_group(), VersionedStore(tiny_icechunk[0]).root_group()
    )
    report = build_store("tiny", path, ["ingest.size=16"])
    assert report.status("ingest") == "fresh" and report.status("attend") == "fresh"
    assert report.status("cluster") != "fresh"


def test_export_zarr_writes_the_same_arrays_for_plain_zarr_and_the_loader(
    tiny_icechunk, tiny_store, tmp_path
):
    out = tmp_path / "plain.zarr"
    assert main(["export-zarr", str(tiny_icechunk[0]), str(out)]) == 0
    assert_same_store(zarr.open_group(str(out), mode="r"), open_root(tiny_store))
    np.testing.assert_array_equal(FeatureStore(out).array("soft"), FeatureStore(tiny_store).array("soft"))
    # the documented lines for plain zarr-python on the repository itself
    import icechunk

    repo = icechunk.Repository.open(icechunk.local_filesystem_storage(str(tiny_icechunk[0])))
    root = zarr.open_group(repo.readonly_session("main").store, mode="r")
    np.testing.assert_array_equal(
        root["bind/vector"][:], zarr.open_group(str(out), mode="r")["bind/vector"][:]
    )


@pytest.fixture
def s3_bucket(monkeypatch, tmp_path):
    """moto's S3 server on 127.0.0.1 with one empty bucket (reset first: moto keeps buckets across
    servers in one process, and other modules' tests leave stores in it)."""
    from fixtures_data import moto_s3

    with moto_s3(monkeypatch, tmp_path) as bucket:
        yield bucket


def soft_features(store: str, capsys, sets=()) -> dict[str, str]:
    """`soft features` on the registry's tiny dataset (FAST_STORE settings); returns what it printed
    as {"stage": snapshot id} for each publish, plus "main"."""
    args = ["features", "--dataset", "tiny", "--store", store, "--no-progress", "--no-report"]
    for s_ in (*FAST_STORE, *sets):
        args += ["--set", s_]
    capsys.readouterr()
    assert main(args) == 0
    out = capsys.readouterr().out
    snapshots = {
        line.split()[1].rstrip(":"): line.split()[-1]
        for line in out.splitlines()
        if line.startswith("published ")
    }
    main_line = [
        line.split()[1] for line in out.splitlines() if line.startswith("snapshot ") and "(main)" in line
    ]
    return {**snapshots, "main": main_line[0]}


def test_an_s3_store_equals_the_local_one(registry, s3_bucket, tiny_icechunk, capsys):
    url = f"s3://{s3_bucket}/stores/tiny"
    printed = soft_features(url, capsys)
    remote = VersionedStore(url)
    assert remote.snapshot_id == printed["main"]
    assert_same_store(remote.root_group(), VersionedStore(tiny_icechunk[0]).root_group())
    publishes = {s.metadata["stage"]: s.id for s in remote.log() if s.kind == "publish"}
    assert publishes == {k: v for k, v in printed.items() if k != "main"}
    assert set(publishes) == set(tiny_icechunk[1].published)
    np.testing.assert_array_equal(
        FeatureStore(url).array("soft"), FeatureStore(tiny_icechunk[0]).array("soft")
    )
    assert soft_features(url, capsys) == {"main": printed["main"]}  # fresh: nothing runs, nothing committed
    assert main(["log", url]) == 0
    assert sum(" publish " in line for line in capsys.readouterr().out.splitlines()) == len(publishes)


def test_worker_processes_write_through_forks_the_coordinator_merges(registry, tmp_path, tiny_icechunk):
    """The processes scheduler pickles each fork to another process and back: same arrays."""
    path = tmp_path / "p.icechunk"
    report = build_store("tiny", path, ["run.workers=2"], scheduler="processes")
    assert report.chunks_run("attend") == 5
    assert_same_store(VersionedStore(path).root_group(), VersionedStore(tiny_icechunk[0]).root_group())


def test_a_local_cluster_of_processes_writes_through_forks_it_sends_back(registry, tmp_path, tiny_icechunk):
    """--scheduler distributed: each task's fork travels to a worker process and back with its result."""
    path = tmp_path / "d.icechunk"
    report = build_store("tiny", path, ["run.workers=2"], scheduler="distributed")
    assert report.chunks_run("attend") == 5
    assert_same_store(VersionedStore(path).root_group(), VersionedStore(tiny_icechunk[0]).root_group())


def test_tcp_workers_that_share_no_folder_with_the_client_build_the_s3_store(
    registry, s3_bucket, tmp_path, tiny_icechunk
):
    """A `dask scheduler` and two `dask worker` processes, started in a folder of their own with
    their own temporary folder, write the store to the S3 server: equal to the local threaded build."""
    from fixtures_data import tcp_cluster

    url = f"s3://{s3_bucket}/stores/cluster"
    elsewhere = tmp_path / "worker_machine"
    with tcp_cluster(tmp_path / "client", cwd=elsewhere) as address:
        report = build_store("tiny", url, scheduler=address)
    assert report.chunks_run("attend") == 5 and report.snapshot == VersionedStore(url).snapshot_id
    assert_same_store(VersionedStore(url).root_group(), VersionedStore(tiny_icechunk[0]).root_group())
    assert not any(p.suffix == ".icechunk" for p in elsewhere.rglob("*"))  # nothing on the workers' disk


# The preload of the worker-kill test: the first worker to start attend's chunk HANG_CHUNK writes its
# pid to the event file and waits to be killed; every later attempt runs normally. The runner's tasks
# call pipeline.engine.tasks.run_chunk, which a worker resolves by name, so the patch reaches them.
HANG_CHUNK = 2
HANG_ONCE = """
import os, time
import pipeline.engine.tasks as tasks

EVENT = {event!r}
# dask imports a preload file once and then reloads it in the worker: wrap the original only
run_chunk = tasks.__dict__.setdefault("_unwrapped_run_chunk", tasks.run_chunk)

def run_chunk_or_wait_for_the_kill(job, *deps):
    if job.stage == "attend" and job.chunk == {chunk}:
        try:
            fd = os.open(EVENT + ".claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return run_chunk(job, *deps)  # the retry after the kill
        os.close(fd)
        with open(EVENT + ".tmp", "w") as f:
            f.write(str(os.getpid()))
        os.replace(EVENT + ".tmp", EVENT)
        time.sleep(600)
    return run_chunk(job, *deps)

tasks.run_chunk = run_chunk_or_wait_for_the_kill
"""


def test_a_worker_killed_mid_task_on_a_cluster_that_shares_no_disk(
    registry, s3_bucket, tmp_path, tiny_icechunk
):
    """SIGKILL the `dask worker` process that is running one of attend's chunks: Dask runs the task
    again on a live worker, the lost task's uncommitted writes die with it, and the S3 store equals
    an uninterrupted build, each chunk committed once."""
    import os
    import signal
    import threading
    import time

    from fixtures_data import tcp_cluster

    url = f"s3://{s3_bucket}/stores/worker-killed"
    event = tmp_path / "hanging"
    preload = tmp_path / "hang_once.py"
    preload.write_text(HANG_ONCE.format(event=str(event), chunk=HANG_CHUNK))
    killed: list[int] = []

    def kill_the_hanging_worker() -> None:
        deadline = time.monotonic() + 600  # only against a hung run; the kill waits for the event
        while not event.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        if event.exists():
            pid = int(event.read_text())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    killer = threading.Thread(target=kill_the_hanging_worker, daemon=True)
    with tcp_cluster(tmp_path / "client", cwd=tmp_path / "worker_machine", preload=preload) as address:
        killer.start()
        report = build_store("tiny", url, scheduler=address)
        killer.join(timeout=60)
    assert killed, "no worker started attend's chunk with the preload (event never written)"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # that worker process is gone
    assert report.chunks_run("attend") == 5
    store = VersionedStore(url)
    publishes = [s for s in store.log() if s.kind == "publish" and s.metadata["stage"] == "attend"]
    assert len(publishes) == 1
    assert_same_store(store.root_group(), VersionedStore(tiny_icechunk[0]).root_group())
    assert store.unfinished_builds() == {}


# ---- faults on S3: a kill -9 of the client mid-build, a publish that stops before main moves ------

# The child of the kill -9 test: `soft features` with a batch commit per chunk, and the committer
# wrapped so that right after attend's KILL_AT-th batch commit the coordinator writes the event file
# (the commit ids) and sleeps: the test kills it on that file (an event, not a polling deadline), so
# the kill lands after a commit S3 holds and before the next one.
KILL_AT = 3
KILLABLE_ON_S3 = """
import os, sys, time
from pathlib import Path
import pipeline.store.versioned as versioned

versioned.COMMIT_EVERY = 1
flush = versioned.BuildCommitter.flush
event, kill_at = Path(sys.argv[1]), int(sys.argv[2])
attend = []

def flush_then_wait(self):
    n = len(self.commits)
    flush(self)
    if self.build.stage == "attend" and len(self.commits) > n:
        attend.append(self.commits[-1])
        if len(attend) == kill_at:
            tmp = event.with_suffix(".tmp")
            tmp.write_text(" ".join(attend))
            os.replace(tmp, event)
            time.sleep(600)

versioned.BuildCommitter.flush = flush_then_wait
from pipeline.cli import main
sys.exit(main(sys.argv[3:]))
"""


def test_kill_9_of_the_client_mid_build_on_s3_then_resume(registry, s3_bucket, tmp_path, tiny_icechunk):
    """SIGKILL `soft features` on an S3 store after attend's third batch commit: the re-run keeps
    what was committed, runs only the rest, and the store equals an uninterrupted build."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    url = f"s3://{s3_bucket}/stores/kill"
    event, log = tmp_path / "committed", tmp_path / "child.log"
    args = ["features", "--dataset", "tiny", "--store", url, "--no-progress"]
    for s_ in FAST_STORE:
        args += ["--set", s_]
    cmd = [sys.executable, "-c", KILLABLE_ON_S3, str(event), str(KILL_AT), *args]
    env = dict(os.environ, SOFT_DATASETS=str(registry.dir))  # the AWS_* variables point at moto
    with open(log, "w") as out:
        proc = subprocess.Popen(
            cmd, env=env, cwd=Path(__file__).resolve().parents[3], stdout=out, stderr=subprocess.STDOUT
        )
        try:
            deadline = time.monotonic() + 300  # only against a hung child; the kill waits for the event
            while not event.exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
    assert event.exists(), log.read_text()[-3000:]
    assert proc.returncode == -signal.SIGKILL
    committed = event.read_text().split()
    assert len(committed) == KILL_AT

    store = VersionedStore(url)
    assert "ingest" in store.current_stages() and "attend" not in store.current_stages()
    assert not store.has_node("attend")  # nothing of the half-built stage reached main
    builds = store.unfinished_builds()
    (key,) = [k for k in builds if k[0] == "attend"]
    done, _ = builds[key]
    branch = f"{versioned.BUILD_PREFIX}{key[0]}-{key[1]}"
    on_branch = [s.id for s in store.log(branch) if s.kind == "chunks"]
    assert set(committed) <= set(on_branch)  # each commit the child made is on S3
    assert len(done) == KILL_AT  # one chunk a commit; the coordinator committed nothing after
    total = 5  # 2 episodes x 10 frames, 4 frames a chunk

    report = build_store("tiny", url)
    assert (report.status("ingest"), report.chunks_run("ingest")) == ("fresh", 0)
    assert report.status("attend") == "resumed"
    assert report.chunks_run("attend") == total - len(done) < total
    after = VersionedStore(url)
    assert_same_store(after.root_group(), VersionedStore(tiny_icechunk[0]).root_group())
    assert after.unfinished_builds() == {} and report.snapshot == after.snapshot_id


def test_a_publish_interrupted_leaves_main_on_the_last_whole_stage(
    registry, s3_bucket, tiny_icechunk, monkeypatch
):
    """The connection drops after a stage's publish commit on its build branch, before main moves:
    main stays on the previous stage's publish, readers of main see the earlier stages whole and
    nothing of that stage, and a re-run publishes it without recomputing a chunk."""
    url = f"s3://{s3_bucket}/stores/publish"
    want = VersionedStore(tiny_icechunk[0])
    order = [s.metadata["stage"] for s in reversed(want.log()) if s.kind == "publish"]
    groups = {s.metadata["stage"]: s.metadata["groups"] for s in want.log() if s.kind == "publish"}
    stage = "describe"
    assert stage in order and order.index(stage) > 1
    earlier = order[: order.index(stage)]
    with monkeypatch.context() as mp, pytest.raises(ConnectionError, match="moving main"):
        _fail_moving_main_to(stage, mp)
        build_store("tiny", url)

    store = VersionedStore(url)
    tip = store.log()[0]
    assert (tip.kind, tip.metadata["stage"]) == ("publish", earlier[-1])
    root = store.root_group()
    assert not any(g in root for g in groups[stage])
    assert stage not in store.current_stages() and set(earlier) <= store.current_stages()
    got, ref = every_array(root), every_array(want.root_group())
    for name in [n for n in ref if n.split("/")[0] in {g for s in earlier for g in groups[s]}]:
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)  # earlier stages whole
    # the stage's publish commit waits on its build branch, every chunk committed
    (key,) = [k for k in store.unfinished_builds() if k[0] == stage]
    assert store.unfinished_builds()[key][0] == frozenset(range(5))

    report = build_store("tiny", url)
    assert all(report.status(s) == "fresh" for s in earlier)
    assert (report.status(stage), report.chunks_run(stage)) == ("resumed", 0)
    after = VersionedStore(url)
    assert_same_store(after.root_group(), want.root_group())
    assert after.unfinished_builds() == {}
    assert report.published[stage] in {s.id for s in after.log()}


def _fail_moving_main_to(stage: str, monkeypatch) -> None:
    """Icechunk's reference update of main to `stage`'s publish commit fails (the connection drops)."""
    import icechunk

    real_reset = icechunk.Repository.reset_branch

    def drop_before_main_moves(self, branch, snapshot_id, **kw):
        if branch == versioned.MAIN and self.lookup_snapshot(snapshot_id).metadata.get("stage") == stage:
            raise ConnectionError(f"connection reset while moving main to {stage}'s publish")
        return real_reset(self, branch, snapshot_id, **kw)

    monkeypatch.setattr(icechunk.Repository, "reset_branch", drop_before_main_moves)


def test_a_resumed_publish_leaves_one_publish_commit_of_the_stage_on_main(
    registry, tmp_path, tiny_icechunk, monkeypatch
):
    import shutil

    path = tmp_path / "copy.icechunk"
    shutil.copytree(tiny_icechunk[0], path)
    sets = ["bind.colour_weight=0.5"]  # bind alone runs again: its inputs are kept under compact retention
    with monkeypatch.context() as mp, pytest.raises(ConnectionError, match="moving main"):
        _fail_moving_main_to("bind", mp)
        build_store("tiny", path, sets)
    report = build_store("tiny", path, sets)
    assert (report.status("bind"), report.chunks_run("bind")) == ("resumed", 0)
    fp = VersionedStore(path).manifest("bind")["fingerprint"]
    publishes = [
        s.id for s in VersionedStore(path).log() if s.kind == "publish" and s.metadata["fingerprint"] == fp
    ]
    assert publishes == [report.published["bind"]]


def _as_another_run(monkeypatch):
    """Commits made inside name another process on another machine, as a second `soft features`
    would (the two runs here share one test process)."""
    import pipeline.store.writers as writers

    ctx = monkeypatch.context()
    m = ctx.__enter__()
    for k, v in {"host": "machine-b", "pid": 4242, "started": 1.0, "command": "soft features b"}.items():
        m.setitem(writers.WRITER, k, v)
    return ctx


def test_two_runs_on_one_s3_store_land_when_their_stages_differ_and_the_later_is_refused_when_not(
    registry, s3_bucket, monkeypatch, capsys
):
    """Run A re-runs bind; while it builds, run B re-runs another stage and publishes first. A's
    publish is rebased onto B's: both land, as they were built. Then both re-run bind with different
    parameters: A, publishing second, is refused with B's name, and its next run lands."""
    from pipeline.store.writers import StoreConflictError

    url = f"s3://{s3_bucket}/stores/two"
    build_store("tiny", url, ["run.retention=all"])  # odin's inputs (attend/keys) stay for run B
    real_publish = versioned.VersionedWriter.publish_build
    other_run: dict[str, list[str]] = {}

    def the_other_run_publishes_first(self, build, *a, **kw):
        sets = other_run.pop(build.stage, None)
        if sets is not None:
            ctx = _as_another_run(monkeypatch)
            try:
                other_run["report"] = build_store("tiny", url, sets)
            finally:
                ctx.__exit__(None, None, None)
        return real_publish(self, build, *a, **kw)

    monkeypatch.setattr(versioned.VersionedWriter, "publish_build", the_other_run_publishes_first)
    mine, theirs = ["bind.colour_weight=0.5"], ["odin.seed=1"]
    other_run["bind"] = theirs
    report = build_store("tiny", url, mine)
    b = other_run.pop("report")
    assert (report.status("bind"), b.status("odin")) == ("recomputed", "recomputed")
    store = VersionedStore(url)
    top = store.log()[0] if store.log()[0].kind == "publish" else store.log()[1]
    assert (top.metadata["stage"], top.metadata["rebased"]["over"][-1]) == ("bind", b.published["odin"])
    built = VersionedStore(url, snapshot=top.metadata["rebased"]["from"])  # A's build, as it published it
    assert_same_store(store.root_group()["bind"], built.root_group()["bind"])
    assert_same_store(
        store.root_group()["odin"], VersionedStore(url, snapshot=b.published["odin"]).root_group()["odin"]
    )
    capsys.readouterr()
    assert main(["log", url]) == 0
    log = capsys.readouterr().out.splitlines()
    assert any(" publish (rebased) " in line and " bind " in line for line in log)
    assert any(" publish " in line and " odin " in line and " 4242@machine-b " in line for line in log)
    both = build_store("tiny", url, mine + theirs, dry_run=True)
    assert {r.status for r in both.stages} <= {"fresh", "disabled"}  # both changes are current

    other_run["bind"] = ["bind.colour_weight=0.9"]
    with pytest.raises(
        StoreConflictError, match=r"pid 4242 on machine-b \(soft features b\).* publish of bind"
    ):
        build_store("tiny", url, ["bind.colour_weight=0.7"])
    b = other_run.pop("report")
    theirs_fp = VersionedStore(url, snapshot=b.published["bind"]).manifest("bind")["fingerprint"]
    assert VersionedStore(url).manifest("bind")["fingerprint"] == theirs_fp
    again = build_store("tiny", url, ["bind.colour_weight=0.7"])
    assert again.status("bind") == "recomputed"
    assert VersionedStore(url).manifest("bind")["fingerprint"] != theirs_fp


# ---- two `soft features` processes at once on one S3 store ------------------------------------

# Each child is a real `soft features` in its own process and working directory, sharing only the
# S3 server. The hooks fix the interleaving with events, not timing: the second run signals once its
# build branch exists; the first publishes only after that, and the second publishes only after the
# first has. So the second's build starts from a main that the first then moves.
TWO_RUNS = """
import sys, time
from pathlib import Path
import pipeline.store.versioned as versioned

role, began, published = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
begin_build, publish_build = versioned.VersionedWriter.begin_build, versioned.VersionedWriter.publish_build

def wait_for(event):
    deadline = time.monotonic() + 300  # only against a hung sibling; the order comes from the events
    while not event.exists():
        if time.monotonic() > deadline:
            sys.exit(f"{role}: no {event.name} after 300 s")
        time.sleep(0.05)

def begin_then_signal(self, *a, **kw):
    build = begin_build(self, *a, **kw)
    if role == "second":
        began.write_text(build.branch)
    return build

def publish_in_order(self, build, *a, **kw):
    wait_for(began if role == "first" else published)
    sid = publish_build(self, build, *a, **kw)
    if role == "first":
        published.write_text(sid)
    return sid

versioned.VersionedWriter.begin_build = begin_then_signal
versioned.VersionedWriter.publish_build = publish_in_order
from pipeline.cli import main
sys.exit(main(sys.argv[4:]))
"""


def test_two_soft_features_processes_at_once_on_one_s3_store_both_land(registry, s3_bucket, tmp_path):
    """Two `soft features` processes re-run different stages of one S3 store at the same time, each
    in its own working directory: the second's build began before the first published, and its
    publish is rebased onto the first's. Both land as they were built, each names its own process,
    and a run with both changes finds nothing to do."""
    import os
    import subprocess
    import sys

    url = f"s3://{s3_bucket}/stores/two-processes"
    base = ["run.retention=all"]  # odin's input (attend/keys) stays on main for the odin run
    build_store("tiny", url, base)
    changes = {"first": ["bind.colour_weight=0.5"], "second": ["odin.seed=1"]}
    began, published = tmp_path / "began", tmp_path / "published"
    env = dict(os.environ, SOFT_DATASETS=str(registry.dir))  # the AWS_* variables point at moto
    procs, logs = {}, {}
    for role, sets in changes.items():
        args = ["features", "--dataset", "tiny", "--store", url, "--no-progress", "--no-report"]
        for s_ in (*FAST_STORE, *base, *sets):
            args += ["--set", s_]
        cwd = tmp_path / role
        cwd.mkdir()
        logs[role] = cwd / "run.log"
        cmd = [sys.executable, "-c", TWO_RUNS, role, str(began), str(published), *args]
        with open(logs[role], "w") as out:
            procs[role] = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT)
    for role, proc in procs.items():
        assert proc.wait(timeout=600) == 0, logs[role].read_text()[-3000:]

    store = VersionedStore(url)
    publishes = {s.metadata["stage"]: s for s in reversed(store.log()) if s.kind == "publish"}  # newest
    first, second = publishes["bind"], publishes["odin"]
    assert first.id == published.read_text()
    assert "rebased" not in first.metadata
    rebased = second.metadata["rebased"]
    # the second was rebased over the first's publish, and over nothing but the first's commits (the
    # first may record its run on main before or after the second reads main's tip)
    by_id = {s.id: s for s in store.log()}
    assert first.id in rebased["over"]
    over = {by_id[sid].metadata["writer"]["pid"] for sid in [*rebased["over"], rebased["onto"]]}
    assert over == {procs["first"].pid}
    pids = {first.metadata["writer"]["pid"], second.metadata["writer"]["pid"]}
    assert pids == {procs["first"].pid, procs["second"].pid}
    # each stage on main is what its run built, and its fingerprint is current on main
    built = VersionedStore(url, snapshot=rebased["from"])
    assert_same_store(store.root_group()["odin"], built.root_group()["odin"])
    assert_same_store(store.root_group()["bind"], VersionedStore(url, snapshot=first.id).root_group()["bind"])
    both = build_store("tiny", url, [*base, *changes["first"], *changes["second"]], dry_run=True)
    assert {r.status for r in both.stages} <= {"fresh", "disabled"}
    assert store.unfinished_builds() == {}
