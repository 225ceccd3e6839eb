"""Two writers on one Icechunk store (real repositories on local disk and on moto's S3 server): a
build whose groups and inputs nobody else touched is rebased onto main's new tip; one that
overlaps is refused with the other writer's name; a live writer's build branch is left alone."""

from __future__ import annotations

import contextlib
import datetime
import os
import socket

import numpy as np
import pytest
from fixtures_data import toy_build

import pipeline.store.writers as writers
from pipeline.store import open_writer
from pipeline.store.versioned import VersionedStore, VersionedWriter
from pipeline.store.writers import StoreConflictError, abandoned, touched

OTHER = {"host": "machine-b", "pid": 4242, "started": 1.0, "command": "soft features --dataset other"}


@contextlib.contextmanager
def as_other_writer(monkeypatch):
    """Commits made inside name another process on another machine, as a second run's would."""
    with monkeypatch.context() as m:
        for k, v in OTHER.items():
            m.setitem(writers.WRITER, k, v)
        yield


@pytest.fixture(params=["local", "s3"])
def location(request, tmp_path, monkeypatch):
    if request.param == "local":
        yield str(tmp_path / "s.icechunk")
        return
    from fixtures_data import moto_s3

    with moto_s3(monkeypatch, tmp_path) as bucket:
        yield f"s3://{bucket}/stores/s"


def _publish(writer: VersionedWriter, build, stages: dict | None = None) -> str:
    attrs = {"stages": stages or {build.stage: {"fingerprint": build.fingerprint}}}
    return writer.publish_build(build, {"fingerprint": build.fingerprint}, [build.stage], attrs)


def test_a_build_of_another_stage_is_rebased_onto_the_other_writers_publish(location, monkeypatch):
    a = open_writer(location)
    _publish(a, toy_build(a, "frames", "f" * 64, 1))
    mine = toy_build(a, "odin", "a" * 64, 10, inputs=["frames"])
    with as_other_writer(monkeypatch):
        b = VersionedWriter(location)
        theirs_sid = _publish(b, toy_build(b, "maskcut", "b" * 64, 20, inputs=["frames"]))
    theirs = VersionedStore(location, snapshot=theirs_sid)
    before = theirs.read_arrays(["maskcut/x"])["maskcut/x"]

    sid = _publish(a, mine, stages={"odin": {"fingerprint": "a" * 64}, "maskcut": {"fingerprint": "stale"}})

    main = VersionedStore(location)
    assert main.snapshot_id == sid
    got = main.read_arrays(["odin/x", "maskcut/x", "frames/x"])
    np.testing.assert_array_equal(got["odin/x"], [10, 10, 11, 11, 12, 12])
    np.testing.assert_array_equal(got["maskcut/x"], [20, 20, 21, 21, 22, 22])
    np.testing.assert_array_equal(got["frames/x"], [1, 1, 2, 2, 3, 3])
    assert main.manifest("odin")["fingerprint"] == "a" * 64
    assert main.manifest("maskcut")["fingerprint"] == "b" * 64
    # main's entry of the other writer's stage wins over this run's older view of it
    assert main.attrs()["stages"] == {"odin": {"fingerprint": "a" * 64}, "maskcut": {"fingerprint": "b" * 64}}
    top = main.log()[0].metadata
    assert top["kind"] == "publish" and top["stage"] == "odin"
    assert top["rebased"]["onto"] == theirs_sid and top["rebased"]["over"][-1] == theirs_sid
    assert not [b for b in main.repository().list_branches() if b.startswith("build-")]
    np.testing.assert_array_equal(theirs.read_arrays(["maskcut/x"])["maskcut/x"], before)  # pinned


@pytest.mark.parametrize(
    ("other_stage", "role"),
    [("odin", "wrote"), ("frames", "read")],
)
def test_a_build_whose_groups_or_inputs_another_writer_published_is_refused_with_its_name(
    location, monkeypatch, other_stage, role
):
    a = open_writer(location)
    _publish(a, toy_build(a, "frames", "f" * 64, 1))
    mine = toy_build(a, "odin", "a" * 64, 10, inputs=["frames"])
    with as_other_writer(monkeypatch):
        b = VersionedWriter(location)
        _publish(b, toy_build(b, other_stage, "b" * 64, 50))
    kept = VersionedStore(location).read_arrays([f"{other_stage}/x"])

    with pytest.raises(StoreConflictError) as e:
        _publish(a, mine)

    msg = str(e.value)
    assert "pid 4242 on machine-b (soft features --dataset other)" in msg
    assert f"publish of {other_stage}" in msg and f"changed {other_stage} that odin {role}" in msg
    assert f"stays on branch {mine.branch}" in msg
    main = VersionedStore(location)
    assert main.manifest(other_stage)["fingerprint"] == "b" * 64
    np.testing.assert_array_equal(
        main.read_arrays([f"{other_stage}/x"])[f"{other_stage}/x"], kept[f"{other_stage}/x"]
    )
    if other_stage != "odin":
        assert not main.has_node("odin")
    assert mine.branch in main.repository().list_branches()


def test_two_runs_building_one_stage_with_the_same_parameters_stop_the_later_committer(location, monkeypatch):
    a = open_writer(location)
    build = a.begin_build("toy", "a" * 64, ["toy"])
    mine = a.committer(build, every=1)
    with as_other_writer(monkeypatch):
        b = VersionedWriter(location)
        same = b.begin_build("toy", "a" * 64, ["toy"])  # resumes the same branch: nothing done yet
        assert same.branch == build.branch and same.base == build.base
        b.write_build(same, lambda s: None, "the other run's first commit")
    fork = mine.fork()
    with pytest.raises(
        StoreConflictError, match=r"pid 4242 on machine-b .* committed to it while this run built toy"
    ):
        mine.add(0, fork)


def test_a_live_writers_build_of_another_fingerprint_stays_and_an_abandoned_one_goes(tmp_path, monkeypatch):
    loc = tmp_path / "s.icechunk"
    with as_other_writer(monkeypatch):  # another machine, just now: cannot be checked, so alive
        toy_build(VersionedWriter(loc), "toy", "b" * 64, 5, chunks=(0,))
    a = open_writer(loc)
    a.begin_build("toy", "a" * 64, ["toy"])
    branches = set(a.repository().list_branches())
    assert {"build-toy-" + "a" * 16, "build-toy-" + "b" * 16} <= branches
    # a build left by a process of this machine that has ended
    with monkeypatch.context() as m:
        m.setitem(writers.WRITER, "host", socket.gethostname())
        m.setitem(writers.WRITER, "pid", 2**22 + 12345)  # above Linux's pid_max: no such process
        toy_build(VersionedWriter(loc), "toy", "c" * 64, 5, chunks=(0,))
    assert "build-toy-" + "c" * 16 in a.repository().list_branches()
    a.begin_build("toy", "a" * 64, ["toy"])
    branches = set(a.repository().list_branches())
    assert "build-toy-" + "c" * 16 not in branches and "build-toy-" + "b" * 16 in branches
    # a build nobody committed to for longer than ABANDONED_AFTER goes too
    tip = next(iter(a.repository().ancestry(branch="build-toy-" + "b" * 16)))
    later = tip.written_at + writers.ABANDONED_AFTER + datetime.timedelta(minutes=1)
    assert not abandoned(tip) and abandoned(tip, now=later)


def test_a_run_record_keeps_the_entry_of_a_stage_another_writer_published_since_this_run_read_main(
    tmp_path, monkeypatch
):
    loc = tmp_path / "s.icechunk"
    a = open_writer(loc)
    _publish(a, toy_build(a, "toy", "a" * 64, 1))
    view = a.attrs()  # this run reads main (and plans against it)
    with as_other_writer(monkeypatch):
        b = VersionedWriter(loc)
        _publish(b, toy_build(b, "toy", "b" * 64, 2))
    a.set_root_attrs(stages={**view["stages"], "other": {"fingerprint": "c"}}, note="run a")
    attrs = VersionedStore(loc).attrs()
    assert attrs["stages"] == {"toy": {"fingerprint": "b" * 64}, "other": {"fingerprint": "c"}}
    assert attrs["note"] == "run a"


def test_a_commit_on_main_that_loses_the_race_is_made_again_on_the_new_tip(tmp_path, monkeypatch):
    loc = tmp_path / "s.icechunk"
    a = open_writer(loc)
    a.set_root_attrs(first=1)
    calls = []

    def change(root, others):
        calls.append([c.meta.get("kind") for c in others])
        if len(calls) == 1:  # another writer commits between this session's start and its commit
            with as_other_writer(monkeypatch):
                VersionedWriter(loc).set_root_attrs(theirs=2)
        root.attrs["mine"] = 3

    a._commit_on_main("test", {"kind": "run"}, change)
    assert calls == [[], ["run"]]
    attrs = VersionedStore(loc).attrs()
    assert (attrs["first"], attrs["theirs"], attrs["mine"]) == (1, 2, 3)
    log = VersionedStore(loc).log()
    assert log[0].metadata["writer"]["pid"] == os.getpid() and log[1].metadata["writer"]["pid"] == 4242


@pytest.mark.parametrize(
    ("meta", "groups"),
    [
        ({"kind": "publish", "groups": ["cluster", "cluster_fit"]}, {"cluster", "cluster_fit"}),
        ({"kind": "retention", "arrays": ["attend/keys", "attend/rollout"]}, {"attend"}),
        ({"kind": "run"}, set()),
        ({"kind": "chunks", "stage": "cluster"}, set()),
        ({"kind": "import"}, None),
        ({}, None),
    ],
)
def test_what_a_commit_on_main_touched_comes_from_its_metadata(meta, groups):
    assert touched(meta) == groups
