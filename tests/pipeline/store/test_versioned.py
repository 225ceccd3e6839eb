"""The Icechunk store on its own (real Icechunk repositories on local disk, small arrays): engine
selection, build branches, batch commits, the one-commit publish, pinned readers."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_data import toy_build as _build

from pipeline.store import (
    MANIFEST_ATTR,
    Store,
    StoreError,
    is_versioned,
    open_root,
    open_store,
    open_writer,
    write_small_array,
)
from pipeline.store.versioned import (
    VersionedStore,
    VersionedWriter,
    decode_chunks,
    encode_chunks,
    export_zarr,
    import_zarr,
    reclaim,
    split_url,
    tag_snapshot,
)


@pytest.mark.parametrize(
    ("location", "versioned"),
    [
        ("s3://bucket/stores/x", True),
        ("gs://bucket/x", True),
        ("data/stores/x.icechunk", True),
        ("data/stores/x.icechunk/", True),
        ("data/stores/x.zarr", False),
        ("data/icechunk/x.zarr", False),
    ],
)
def test_the_engine_follows_the_store_location(location, versioned):
    assert is_versioned(location) is versioned
    assert isinstance(open_store(location), VersionedStore) is versioned


def test_an_object_store_url_needs_a_prefix_and_pins_need_icechunk(tmp_path):
    assert split_url("s3://b/a/b/") == ("s3", "b", "a/b")
    with pytest.raises(StoreError, match="bucket and a prefix"):
        split_url("s3://bucket")
    with pytest.raises(StoreError, match="need an Icechunk store"):
        open_store(tmp_path / "s.zarr", snapshot="ABC")


def test_chunk_ranges_round_trip():
    chunks = {0, 1, 2, 3, 5, 7, 8, 100}
    text = encode_chunks(chunks)
    assert text == "0-3,5,7-8,100"
    assert decode_chunks(text) == chunks
    assert decode_chunks("") == set()


def test_batches_hold_their_chunks_and_the_publish_is_one_commit_on_main(tmp_path):
    loc = tmp_path / "s.icechunk"
    writer = open_writer(loc)
    assert isinstance(writer, VersionedWriter) and not writer.exists()
    build = _build(writer, "toy", "f" * 64, 10, every=2)
    assert build.done == {0, 1, 2}
    # chunks committed, not published: main has nothing, the build branch says what is done
    assert not VersionedStore(loc).exists()
    assert VersionedStore(loc).unfinished_builds() == {("toy", "f" * 16): (frozenset({0, 1, 2}), False)}
    sid = writer.publish_build(build, {"fingerprint": "f" * 64, "params": {"a": 1}}, ["toy"], {"n": 6})
    reader = VersionedStore(loc)
    assert reader.snapshot_id == sid
    np.testing.assert_array_equal(reader.read_arrays(["toy/x"])["toy/x"], [10, 10, 11, 11, 12, 12])
    assert reader.manifest("toy")["arrays"] == ["toy/x"] and reader.attrs()["n"] == 6
    assert reader.unfinished_builds() == {}
    kinds = [s.kind for s in reader.log()]
    assert kinds[0] == "publish" and kinds.count("publish") == 1
    assert kinds[1:3] == ["chunks", "chunks"]  # two batches of at most two chunks
    top = reader.log()[0].metadata
    assert (top["stage"], top["fingerprint"], top["params"]) == ("toy", "f" * 64, {"a": 1})


def test_a_batch_is_committed_early_once_its_time_is_up(tmp_path):
    """With large chunks a batch of `every` may take hours: past `seconds` since the last commit,
    the next finished chunk commits what is pending."""
    loc = tmp_path / "s.icechunk"
    fast = _build(open_writer(loc), "toy", "e" * 64, 5, every=100, seconds=0.0)
    batches = [s for s in VersionedStore(loc).log(f"build-toy-{'e' * 16}") if s.kind == "chunks"]
    assert [decode_chunks(s.metadata["chunks"]) for s in reversed(batches)] == [{0}, {1}, {2}]
    assert fast.done == {0, 1, 2}
    slow = _build(open_writer(tmp_path / "t.icechunk"), "toy", "e" * 64, 5, every=100, seconds=3600.0)
    assert slow.done == {0, 1, 2}
    batches = [
        s for s in VersionedStore(tmp_path / "t.icechunk").log(f"build-toy-{'e' * 16}") if s.kind == "chunks"
    ]
    assert len(batches) == 1  # the final flush only


def test_a_commit_rewrites_only_the_manifest_shard_its_chunks_fall_in(tmp_path):
    """Manifest splitting (MANIFEST_SPLIT chunks a shard along frames): after a commit of 4 shards'
    worth of chunks, a one-chunk commit writes one shard, not the array's whole manifest; a reopened
    repository keeps the setting."""
    import zarr

    from pipeline.store.versioned import MANIFEST_SPLIT

    path = tmp_path / "s.icechunk"
    repo = VersionedWriter(path).repository(create=True)
    session = repo.writable_session("main")
    root = zarr.open_group(session.store, mode="w", zarr_format=3)
    root.create_array("x", shape=(4 * MANIFEST_SPLIT, 2), chunks=(1, 2), dtype="f4")[:] = 1.0
    session.commit("all chunks")
    manifests = path / "manifests"
    first = {f.name: f.stat().st_size for f in manifests.iterdir()}
    assert len(first) == 4
    session = repo.writable_session("main")
    zarr.open_group(session.store, mode="r+")["x"][0] = 2.0
    session.commit("one chunk")
    added = [f.stat().st_size for f in manifests.iterdir() if f.name not in first]
    assert len(added) == 1 and added[0] < sum(first.values()) / 2
    reopened = VersionedStore(path)
    assert float(reopened.root_group()["x"][0, 0]) == 2.0 and float(reopened.root_group()["x"][-1, 0]) == 1.0
    assert VersionedWriter(path).repository().config.manifest.splitting is not None


def test_a_pinned_reader_keeps_its_snapshot_and_a_tag_names_one(tmp_path):
    loc = tmp_path / "s.icechunk"
    writer = open_writer(loc)
    first = writer.publish_build(_build(writer, "toy", "a" * 64, 10), {"fingerprint": "a" * 64}, ["toy"], {})
    tag_snapshot(str(loc), "v1")
    pinned = VersionedStore(loc, snapshot=first)
    old = pinned.read_arrays(["toy/x"])["toy/x"]
    writer.publish_build(_build(writer, "toy", "b" * 64, 50), {"fingerprint": "b" * 64}, ["toy"], {})
    np.testing.assert_array_equal(pinned.read_arrays(["toy/x"])["toy/x"], old)
    np.testing.assert_array_equal(VersionedStore(loc, tag="v1").read_arrays(["toy/x"])["toy/x"], old)
    assert VersionedStore(loc).read_arrays(["toy/x"])["toy/x"][0] == 50
    with pytest.raises(StoreError, match="no tag nosuch"):
        VersionedStore(loc, tag="nosuch").exists()


def test_a_build_goes_on_over_a_run_record_and_starts_over_once_its_input_is_republished(tmp_path):
    loc = tmp_path / "s.icechunk"
    writer = open_writer(loc)
    writer.publish_build(_build(writer, "toy", "a" * 64, 10), {"fingerprint": "a" * 64}, ["toy"], {})
    partial = _build(writer, "other", "c" * 64, 0, chunks=(0,), inputs=["toy"])
    assert VersionedStore(loc).unfinished_builds()[("other", "c" * 16)][0] == {0}
    writer.set_root_attrs(note="main moved")  # the root attributes only: the build can go on
    assert VersionedStore(loc).unfinished_builds()[("other", "c" * 16)][0] == {0}
    resumed = writer.begin_build("other", "c" * 64, ["other"], inputs=["toy"])
    assert resumed.done == {0} and resumed.base == partial.base
    # the group it reads is published again (new values): what it built from is gone
    writer.publish_build(_build(writer, "toy", "b" * 64, 50), {"fingerprint": "b" * 64}, ["toy"], {})
    assert VersionedStore(loc).unfinished_builds() == {}
    again = writer.begin_build("other", "c" * 64, ["other"], inputs=["toy"])
    assert again.done == set() and again.base != partial.base


def test_export_writes_a_plain_zarr_store_and_keeps_an_earlier_one_on_refusal(tmp_path):
    loc = tmp_path / "s.icechunk"
    writer = open_writer(loc)

    def fit(session):
        write_small_array(session, "toy/fit/reference", np.arange(3, dtype=np.int64))

    build = _build(writer, "toy", "a" * 64, 10)
    writer.write_build(build, fit, "fit")
    writer.publish_build(build, {"fingerprint": "a" * 64}, ["toy"], {"schema_version": 0})
    out, sid = export_zarr(str(loc), tmp_path / "out.zarr")
    assert sid == VersionedStore(loc).snapshot_id
    plain = Store(out)
    np.testing.assert_array_equal(plain.read_arrays(["toy/x"])["toy/x"], [10, 10, 11, 11, 12, 12])
    np.testing.assert_array_equal(plain.read_arrays(["toy/fit/reference"])["toy/fit/reference"], [0, 1, 2])
    assert plain.manifest("toy")["fingerprint"] == "a" * 64
    assert dict(open_root(out).attrs) == {"schema_version": 0}
    assert MANIFEST_ATTR in dict(open_root(out / "toy").attrs)
    with pytest.raises(StoreError, match="exists"):
        export_zarr(str(loc), out)
    assert Store(out).read_arrays(["toy/x"])  # the refusal left it as it was


@pytest.mark.integration  # the session's tiny store: every stage with the embedded backbone
def test_import_zarr_converts_a_directory_store_that_the_next_run_finds_current(
    registry, tiny_store, tmp_path, capsys
):
    import shutil

    from fixtures_data import build_store

    from pipeline.cli import main

    source = tmp_path / "s.zarr"
    shutil.copytree(tiny_store, source)
    before = sorted(str(f.relative_to(source)) for f in source.rglob("*"))
    dest = tmp_path / "s.icechunk"
    assert main(["log", str(source)]) == 2
    assert f"soft import-zarr {source} {tmp_path / 's'}.icechunk" in capsys.readouterr().err
    assert main(["import-zarr", str(source), str(dest)]) == 0
    sid = VersionedStore(dest).snapshot_id
    assert sid in capsys.readouterr().out
    assert sorted(str(f.relative_to(source)) for f in source.rglob("*")) == before  # only read
    plain, ice = Store(source), VersionedStore(dest)
    names = sorted(plain.published_arrays())
    assert names == sorted(ice.published_arrays()) and plain.attrs() == ice.attrs()
    for name, a in plain.read_arrays(names).items():
        np.testing.assert_array_equal(ice.read_arrays([name])[name], a, err_msg=name)
    report = build_store("tiny", dest)  # the fixture's settings: nothing to do
    assert {r.status for r in report.stages} <= {"fresh", "disabled"}
    assert VersionedStore(dest).snapshot_id == sid  # and nothing committed
    [entry] = [s for s in VersionedStore(dest).log() if s.kind == "import"]
    assert entry.id == sid and entry.metadata["arrays"] >= len(names)
    with pytest.raises(StoreError, match="already holds a feature store"):
        import_zarr(source, str(dest))


def _disk_bytes(path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def test_gc_deletes_what_only_expired_snapshots_held_and_keeps_tags_and_main(tmp_path, capsys):
    import datetime

    from pipeline.cli import main

    loc = tmp_path / "s.icechunk"
    writer = open_writer(loc)
    writer.publish_build(_build(writer, "toy", "a" * 64, 10), {"fingerprint": "a" * 64}, ["toy"], {})
    tag_snapshot(str(loc), "kept")
    writer.publish_build(_build(writer, "old", "b" * 64, 20), {"fingerprint": "b" * 64}, ["old"], {})
    writer.publish_build(_build(writer, "old", "c" * 64, 30), {"fingerprint": "c" * 64}, ["old"], {})
    writer.drop_arrays(["toy/x"], "compact")  # the tag still reaches it
    before = _disk_bytes(loc)
    assert reclaim(str(loc), datetime.timedelta(days=1)).chunks == 0  # everything is younger
    assert main(["gc", str(loc), "--keep-days", "0"]) == 0
    out = capsys.readouterr().out
    assert "expired" in out and "deleted" in out
    assert _disk_bytes(loc) < before  # the first "old" build's chunks are gone
    np.testing.assert_array_equal(
        VersionedStore(loc).read_arrays(["old/x"])["old/x"], [30, 30, 31, 31, 32, 32]
    )
    np.testing.assert_array_equal(
        VersionedStore(loc, tag="kept").read_arrays(["toy/x"])["toy/x"], [10, 10, 11, 11, 12, 12]
    )
    assert not VersionedStore(loc).has_node("toy/x")
    assert main(["gc", str(tmp_path / "plain.zarr")]) == 2  # a directory store: refused, named
    assert "zarr directory" in capsys.readouterr().err


def test_sizes_of_an_icechunk_store_are_its_chunks_and_metadata_as_in_a_directory(tmp_path):
    """Known answer: 12345 uncompressed bytes in chunks of 5000 are three whole chunks (zarr pads
    the last), 15000 bytes, plus a fit array; `node_bytes` and `layout` say the same of an Icechunk
    store as of a directory store."""
    import icechunk
    import zarr

    values = (np.arange(12345) % 251).astype(np.uint8)

    def fill(root: zarr.Group) -> None:
        root.attrs["n"] = 1
        x = root.create_array("toy/x", shape=values.shape, chunks=(5000,), dtype="u1", compressors=None)
        x[:] = values
        write_small_array(root, "toy/fit/ref", np.arange(7, dtype=np.int64))

    directory = tmp_path / "s.zarr"
    fill(open_root(directory, "a"))
    location = tmp_path / "s.icechunk"
    repo = icechunk.Repository.create(icechunk.local_filesystem_storage(str(location)))
    session = repo.writable_session("main")
    fill(zarr.open_group(session.store, mode="a", zarr_format=3))
    session.commit("toy")

    plain, ice = Store(directory), VersionedStore(location)
    assert plain.node_bytes("toy/x") - (directory / "toy/x/zarr.json").stat().st_size == 15000
    for name in ("toy", "toy/x", "toy/fit", "toy/fit/ref"):
        assert ice.node_bytes(name) == plain.node_bytes(name) > 0, name
    group_doc = (directory / "toy/zarr.json").stat().st_size
    assert ice.node_bytes("toy") == ice.node_bytes("toy/x") + ice.node_bytes("toy/fit") + group_doc
    assert ice.node_bytes("nosuch") == plain.node_bytes("nosuch") == 0
    assert ice.layout() == plain.layout()
    (x,) = ice.layout()["toy"]
    assert (x.name, x.shape, x.chunks, x.raw_bytes) == ("toy/x", (12345,), (5000,), 12345)


@pytest.mark.parametrize(
    ("location", "name", "masks"),
    [
        ("data/stores/mw_hammer.zarr", "mw_hammer.zarr", "data/stores/mw_hammer_masks"),
        ("data/stores/mw_hammer.icechunk/", "mw_hammer.icechunk", "data/stores/mw_hammer_masks"),
        ("s3://bucket/stores/mw_hammer", "mw_hammer", "mw_hammer_masks"),
        ("gs://bucket/mw_hammer/", "mw_hammer", "mw_hammer_masks"),
    ],
)
def test_a_store_location_has_a_name_and_local_outputs_beside_it(location, name, masks):
    from pathlib import Path

    from pipeline.store import beside_store, location_name

    assert location_name(location) == name
    assert beside_store(location, Path(name).stem + "_masks") == Path(masks)
