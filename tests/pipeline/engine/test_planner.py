"""The planner alone: toy stages, a hand-written published state, no store, registry or Dask."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.stage import Stage, param
from pipeline.engine.config import Config, ConfigError, DatasetEntry, RunParams
from pipeline.engine.planner import PublishedState, Status, describe_plan, plan

N_FRAMES, CHUNK = 10, 4  # 3 chunks


@dataclass(frozen=True)
class Toy:
    x: int = param(1, help="a result-defining parameter")
    batch: int = param(8, help="an execution setting", fingerprint=False)
    enabled: bool = True


def _copy(params, inputs, state=None):
    return {}


def toy_stages(version_b: str = "1") -> list[Stage]:
    """ingest -> a -> b -> c, and d reading a directly. a writes a big array b reads, named like the
    backbone tensor retention "compact" drops (schemas.specs.BULK)."""
    return [
        Stage("ingest", Toy, ("source/x",), ("frames/x",), _copy),
        Stage("a", Toy, ("frames/x",), ("a/small", "attend/keys"), _copy),
        Stage("b", Toy, ("attend/keys",), ("b/out",), _copy, version=version_b),
        Stage("c", Toy, ("b/out",), ("c/out",), _copy),
        Stage("d", Toy, ("a/small",), ("d/out",), _copy),
    ]


def config(**params: Toy) -> Config:
    entry = DatasetEntry("toy", "lerobot", {}, {}, Path("toy.toml"))
    stage_params = {n: params.get(n, Toy()) for n in ("ingest", "a", "b", "c", "d")}
    return Config(entry, stage_params, RunParams(chunk_frames=CHUNK))


SOURCE = {"source": {"kind": "toy", "content": "abc"}, "code": {}}


def published_from(plans, **state) -> PublishedState:
    """The state a store would have after every planned stage was published."""
    manifests = {}
    for p in plans:
        for g in p.groups:
            manifests[g] = {**p.identity, "fingerprint": p.fingerprint}
    return PublishedState(manifests=manifests, **state)


def by_name(plans):
    return {p.stage.name: p for p in plans}


def first_build():
    plans = plan(toy_stages(), config(), PublishedState(), SOURCE, N_FRAMES)
    return plans, published_from(plans)


def test_empty_store_plans_every_chunk_and_a_published_one_nothing():
    plans, published = first_build()
    assert all(p.status == Status.NEW and p.todo == [0, 1, 2] for p in plans)
    again = plan(toy_stages(), config(), published, SOURCE, N_FRAMES)
    assert all(p.status == Status.FRESH and not p.runs for p in again)


def test_a_parameter_recomputes_its_stage_and_downstream_an_execution_setting_nothing():
    _, published = first_build()
    p = by_name(plan(toy_stages(), config(b=Toy(x=2)), published, SOURCE, N_FRAMES))
    assert p["b"].status == Status.STALE and p["b"].reason == "parameters changed: b.x: 1 -> 2"
    assert p["c"].status == Status.STALE and p["c"].reason == "upstream changed: b"
    assert {n for n, q in p.items() if q.status == Status.FRESH} == {"ingest", "a", "d"}
    same = plan(toy_stages(), config(b=Toy(batch=1)), published, SOURCE, N_FRAMES)
    assert all(q.status == Status.FRESH for q in same)


def test_version_override_and_source_change_are_named():
    _, published = first_build()
    p = by_name(plan(toy_stages(version_b="2"), config(), published, SOURCE, N_FRAMES))
    assert p["b"].reason == "code version 1 -> 2" and p["a"].status == Status.FRESH
    moved = {**SOURCE, "source": {"kind": "toy", "content": "abd"}}
    p = by_name(plan(toy_stages(), config(), published, moved, N_FRAMES))
    assert p["ingest"].reason == "source changed: content"
    assert all(q.status == Status.STALE for q in p.values())


def test_resume_runs_only_the_missing_chunks():
    _, published = first_build()
    fp_b = by_name(plan(toy_stages(), config(b=Toy(x=2)), published, SOURCE, N_FRAMES))["b"].fingerprint
    partial = dataclasses.replace(published, chunks={PublishedState.key("b", fp_b): frozenset({0, 2})})
    p = by_name(plan(toy_stages(), config(b=Toy(x=2)), partial, SOURCE, N_FRAMES))
    assert p["b"].status == Status.RESUME and p["b"].todo == [1]
    assert p["b"].reason == "2 of 3 chunks already done"


def test_only_from_and_force():
    _, published = first_build()
    with pytest.raises(ConfigError, match="--only c: upstream stage b is not up to date"):
        plan(toy_stages(), config(b=Toy(x=2)), published, SOURCE, N_FRAMES, only="c")
    p = by_name(plan(toy_stages(), config(d=Toy(x=5)), published, SOURCE, N_FRAMES, only="d"))
    assert p["d"].status == Status.STALE and all(p[n].status == Status.FRESH for n in "abc")
    p = by_name(plan(toy_stages(), config(b=Toy(x=2), c=Toy(x=3)), published, SOURCE, N_FRAMES, only="b"))
    assert p["b"].status == Status.STALE and p["c"].status == Status.SKIPPED and not p["c"].todo
    p = by_name(plan(toy_stages(), config(), published, SOURCE, N_FRAMES, from_stage="b"))
    assert {n for n, q in p.items() if q.status == Status.FORCED} == {"b", "c"}
    p = plan(toy_stages(), config(), published, SOURCE, N_FRAMES, force=True)
    assert all(q.status == Status.FORCED and q.todo == [0, 1, 2] for q in p)
    for flag in ("only", "from_stage"):
        with pytest.raises(ConfigError, match="no such stage"):
            plan(toy_stages(), config(), published, SOURCE, N_FRAMES, **{flag: "zz"})


def test_a_disabled_stage_that_another_reads_is_refused():
    with pytest.raises(ConfigError, match="stage b needs a, which is disabled"):
        plan(toy_stages(), config(a=Toy(enabled=False)), PublishedState(), SOURCE, N_FRAMES)
    p = by_name(plan(toy_stages()[:3] + toy_stages()[4:], config(), PublishedState(), SOURCE, N_FRAMES))
    assert "c" not in p


def test_dropped_arrays_come_back_only_when_needed():
    _, published = first_build()
    dropped = dataclasses.replace(
        published, missing={"attend": frozenset({"attend/keys"})}, retention="compact"
    )
    assert all(q.status == Status.FRESH for q in plan(toy_stages(), config(), dropped, SOURCE, N_FRAMES))
    p = by_name(plan(toy_stages(), config(b=Toy(x=2)), dropped, SOURCE, N_FRAMES))
    assert p["a"].status == Status.RESTORE and p["a"].todo == [0, 1, 2]
    assert p["a"].reason == "attend/keys dropped by retention, needed by b"
    assert (
        p["a"].fingerprint
        == by_name(plan(toy_stages(), config(), published, SOURCE, N_FRAMES))["a"].fingerprint
    )
    p = by_name(plan(toy_stages(), config(d=Toy(x=2)), dropped, SOURCE, N_FRAMES))
    assert p["a"].status == Status.FRESH  # d reads a/small, which is there
    p = by_name(plan(toy_stages(), config(), dropped, SOURCE, N_FRAMES, retention="all"))
    assert p["a"].status == Status.RESTORE and "kept under retention all: attend/keys" in p["a"].reason
    assert p["ingest"].status == Status.FRESH  # frames/x is there: the walk stops
    text = describe_plan(list(p.values()))
    assert "restore" in text and "3 of 3 chunks" in text


def test_fingerprints_are_stable_values():
    a = plan(toy_stages(), config(), PublishedState(), SOURCE, N_FRAMES)
    b = plan(toy_stages(), config(), PublishedState(), SOURCE, N_FRAMES)
    assert [p.fingerprint for p in a] == [p.fingerprint for p in b]
    assert len({p.fingerprint for p in a}) == len(a)
    assert np.all([len(p.fingerprint) == 64 for p in a])


def test_a_publish_cut_between_groups_is_finished_not_trusted():
    stages = toy_stages()
    stages[1] = dataclasses.replace(stages[1], writes=("attend/keys", "a/small"))  # freshness: attend/
    first = plan(stages, config(), PublishedState(), SOURCE, N_FRAMES)
    new = by_name(plan(stages, config(a=Toy(x=2)), PublishedState(), SOURCE, N_FRAMES))["a"]
    arrays = ["a/small", "attend/keys"]
    manifests = dict(published_from(first).manifests)
    manifests["attend"] = {**new.identity, "fingerprint": new.fingerprint, "arrays": arrays}  # swapped in
    manifests["a"] = {**manifests["a"], "arrays": arrays}  # the cut came before a/ moved
    done = {PublishedState.key("a", new.fingerprint): frozenset({0, 1, 2})}
    p = by_name(plan(stages, config(a=Toy(x=2)), PublishedState(manifests, done), SOURCE, N_FRAMES))["a"]
    assert (
        p.status == Status.RESUME and p.todo == [] and p.reason == "publish interrupted: a not swapped in yet"
    )
    p = by_name(plan(stages, config(a=Toy(x=2)), PublishedState(manifests), SOURCE, N_FRAMES))["a"]
    assert p.status == Status.STALE and p.reason == "partly published: a hold another build"


def test_downstream_walks_readers():
    from pipeline.engine.planner import downstream

    stages = toy_stages()
    assert downstream("a", stages) == {"a", "b", "c", "d"}


def test_arrays_needed_follows_optional_reads_only_into_the_writes_they_change():
    from pipeline.engine.planner import arrays_needed

    stages = [
        Stage("ingest", Toy, ("source/x",), ("frames/x",), _copy),
        Stage("crf", Toy, ("frames/x",), ("crf/masks",), _copy),
        Stage(
            "desc",
            Toy,
            ("frames/x",),
            ("desc/slots", "desc/geometry"),
            _copy,
            optional_reads=("crf/masks",),
            optional_changes=("desc/geometry",),
        ),
        Stage("vec", Toy, ("desc/slots",), ("vec/out",), _copy),
        Stage("geo", Toy, ("desc/geometry",), ("geo/out",), _copy),
    ]
    assert arrays_needed("vec/out", stages) == {"vec/out", "desc/slots", "frames/x"}
    assert arrays_needed("geo/out", stages) == {"geo/out", "desc/geometry", "crf/masks", "frames/x"}
    undeclared = [dataclasses.replace(s, optional_changes=None) for s in stages]
    assert "crf/masks" in arrays_needed("vec/out", undeclared)  # by default an optional read changes all


def optional_stages() -> list[Stage]:
    """ingest -> m, and c reading m's attend/keys (a name retention "compact" drops) optionally,
    only when c.x > 1 (`Stage.uses_optional`)."""
    return [
        Stage("ingest", Toy, ("source/x",), ("frames/x",), _copy),
        Stage("m", Toy, ("frames/x",), ("attend/keys",), _copy),
        Stage(
            "c",
            Toy,
            ("frames/x",),
            ("c/out",),
            _copy,
            optional_reads=("attend/keys",),
            uses_optional=lambda p: ("attend/keys",) if p.x > 1 else (),
        ),
    ]


def optional_config(m: Toy = Toy(), c: Toy = Toy()) -> Config:
    entry = DatasetEntry("toy", "lerobot", {}, {}, Path("toy.toml"))
    return Config(entry, {"ingest": Toy(), "m": m, "c": c}, RunParams(chunk_frames=CHUNK))


def test_an_optional_read_the_parameters_ignore_is_not_upstream():
    """Enabling or rebuilding the producer of an optional read the reader's parameters ignore
    leaves the reader's fingerprint alone; once its parameters use the read, it counts."""

    def c_plan(m: Toy, c: Toy, published: PublishedState | None = None, **kw):
        published = published or PublishedState()
        return by_name(plan(optional_stages(), optional_config(m, c), published, SOURCE, N_FRAMES, **kw))

    off, on = Toy(enabled=False), Toy()
    assert c_plan(on, Toy())["c"].fingerprint == c_plan(off, Toy())["c"].fingerprint
    assert c_plan(on, Toy())["c"].identity["upstream"].keys() == {"ingest"}
    assert c_plan(on, Toy(x=2))["c"].fingerprint != c_plan(off, Toy(x=2))["c"].fingerprint
    assert c_plan(on, Toy(x=2))["c"].identity["upstream"].keys() == {"ingest", "m"}
    for x, rebuilt in ((1, False), (2, True)):
        published = published_from(
            plan(optional_stages(), optional_config(on, Toy(x=x)), PublishedState(), SOURCE, N_FRAMES)
        )
        p = c_plan(Toy(x=5), Toy(x=x), published)
        assert p["m"].status == Status.STALE
        assert p["c"].status == (Status.STALE if rebuilt else Status.FRESH), x
        forced = c_plan(on, Toy(x=x), published, from_stage="m")
        assert {n for n, q in forced.items() if q.status == Status.FORCED} == (
            {"m", "c"} if rebuilt else {"m"}
        )
    built = plan(optional_stages(), optional_config(on, Toy(x=3)), PublishedState(), SOURCE, N_FRAMES)
    dropped = published_from(built, missing={"attend": frozenset({"attend/keys"})}, retention="compact")
    assert c_plan(on, Toy(x=1), dropped)["m"].status == Status.FRESH  # c runs, and ignores attend/keys
    assert c_plan(on, Toy(x=2), dropped)["m"].status == Status.RESTORE


def test_arrays_needed_follows_only_the_optional_reads_the_parameters_use():
    from pipeline.engine.planner import arrays_needed, needed_by

    stages = optional_stages()
    assert arrays_needed("c/out", stages) == {"c/out", "frames/x", "attend/keys"}  # without a config: all
    assert arrays_needed("c/out", stages, optional_config()) == {"c/out", "frames/x"}
    assert needed_by("c/out", stages, optional_config(c=Toy(x=2)))["attend/keys"] == "c/out"
