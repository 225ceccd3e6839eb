"""The loader on a store written by the real runner: round trips, DataLoader workers, history, errors, writers."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
import zarr
from fixtures_data import build_store, build_tiny_once, expected_action, expected_state

from pipeline.consumers.loader import FeatureStore, LoaderError, StoreBusyError, StoreChangedError
from pipeline.store import StoreError
from pipeline.store.lock import StoreLock

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone

features = build_store


@pytest.fixture(scope="module")
def store(tiny_store):
    """Two episodes of 10 frames through every stage (background off), built once per session."""
    return tiny_store


@pytest.fixture
def store_copy(store, tmp_path, registry):
    """A private copy of the store that a test may rebuild (registry: `tiny` is the same dataset)."""
    dst = tmp_path / "copy.zarr"
    shutil.copytree(store, dst)
    return dst


def raw(store, name):
    return zarr.open_group(str(store), mode="r")[name][...]


def test_round_trip_per_episode(store):
    fs = FeatureStore(store)
    eps = fs.episodes("soft")
    assert [e.index for e in eps] == [0, 1] and [len(e.action) for e in eps] == [10, 10]
    vec = raw(store, "bind/vector")
    np.testing.assert_array_equal(np.concatenate([e.features for e in eps]), vec)
    for e in eps:  # actions and states against what the fixture wrote into the LeRobot dataset
        np.testing.assert_array_equal(e.frame_index, np.arange(10))
        np.testing.assert_allclose(e.action, [expected_action(e.index, k) for k in range(10)])
        np.testing.assert_allclose(e.state, [expected_state(e.index, k) for k in range(10)])
        assert e.task == "pick up the cup"
    for feature, name in [("flat_cls", "flat_cls/vector"), ("flat_pool", "flat_pool/vector")]:
        np.testing.assert_array_equal(
            np.concatenate([e.features for e in fs.episodes(feature)]), raw(store, name)
        )
    slots = fs.episodes("describe/slots", state=False)
    assert slots[0].state is None
    np.testing.assert_array_equal(np.concatenate([e.features for e in slots]), raw(store, "describe/slots"))
    np.testing.assert_array_equal(fs.array("cluster/labels"), raw(store, "cluster/labels"))


def test_feature_sets_lists_only_current_stages(store):
    sets = FeatureStore(store).feature_sets()
    assert sets[:3] == ["flat_cls", "flat_pool", "soft"]
    assert "describe/slots" in sets and "frames/action" in sets
    assert not any(s.startswith("background/") for s in sets)  # disabled
    assert "episodes/index" not in sets  # not per-frame


def test_torch_dataset_items_and_dataloader_with_two_workers(store):
    fs = FeatureStore(store)
    ds = fs.torch_dataset("soft")
    vec, act, state = raw(store, "bind/vector"), raw(store, "frames/action"), raw(store, "frames/state")
    item = ds[13]
    assert item["index"] == 13 and item["episode"] == 1
    np.testing.assert_array_equal(item["feature"].numpy(), vec[13])
    np.testing.assert_array_equal(item["action"].numpy(), act[13])
    np.testing.assert_array_equal(item["state"].numpy(), state[13])
    assert "history" not in item
    seen = []
    loader = torch.utils.data.DataLoader(ds, batch_size=3, shuffle=True, num_workers=2)
    for b in loader:
        idx = b["index"].numpy()
        np.testing.assert_array_equal(b["feature"].numpy(), vec[idx])
        np.testing.assert_array_equal(b["action"].numpy(), act[idx])
        seen += idx.tolist()
    assert sorted(seen) == list(range(20))


def test_dataset_pickles_without_open_arrays(store):
    ds = FeatureStore(store).torch_dataset("flat_cls", history=2)
    ds[0]  # opens the arrays in this process
    clone = pickle.loads(pickle.dumps(ds))
    assert clone.reader._arrays is None
    np.testing.assert_array_equal(clone[7]["history"].numpy(), ds[7]["history"].numpy())


@pytest.mark.parametrize("cache_bytes", [0, 64 << 20], ids=["zarr-reads", "in-memory"])
def test_history_stays_in_its_episode_and_pads_with_the_first_frame(store, cache_bytes):
    fs = FeatureStore(store, cache_bytes=cache_bytes)
    vec = raw(store, "bind/vector")
    ds = fs.torch_dataset("soft", history=3, state=False)
    for first in (0, 10):
        h0 = ds[first]["history"].numpy()
        assert h0.shape == (3, vec.shape[1])
        np.testing.assert_array_equal(h0, vec[[first] * 3])
        np.testing.assert_array_equal(ds[first + 1]["history"].numpy(), vec[[first] * 3])
        np.testing.assert_array_equal(ds[first + 2]["history"].numpy(), vec[[first, first, first + 1]])
        np.testing.assert_array_equal(
            ds[first + 5]["history"].numpy(), vec[[first + 2, first + 3, first + 4]]
        )
    # restricting to one episode keeps the episode's own bounds
    one = fs.torch_dataset("soft", history=2, episodes=[1])
    assert len(one) == 10 and one[0]["index"] == 10
    np.testing.assert_array_equal(one[0]["history"].numpy(), vec[[10, 10]])


@pytest.mark.parametrize("cache_bytes", [0, 64 << 20], ids=["zarr-reads", "in-memory"])
def test_numpy_batches_cover_every_frame_once(store, cache_bytes):
    fs = FeatureStore(store, cache_bytes=cache_bytes)
    vec = raw(store, "flat_cls/vector")
    batches = list(fs.batches("flat_cls", batch_size=6, history=2, seed=3))
    assert [len(b["index"]) for b in batches] == [6, 6, 6, 2]
    idx = np.concatenate([b["index"] for b in batches])
    assert sorted(idx.tolist()) == list(range(20)) and not np.array_equal(idx, np.arange(20))
    ds = fs.torch_dataset("flat_cls", history=2)
    for b in batches:
        assert isinstance(b["feature"], np.ndarray) and b["history"].shape == (
            len(b["index"]),
            2,
            vec.shape[1],
        )
        np.testing.assert_array_equal(b["feature"], vec[b["index"]])
        np.testing.assert_array_equal(b["history"][0], ds[int(b["index"][0])]["history"].numpy())
    again = np.concatenate([b["index"] for b in fs.batches("flat_cls", batch_size=6, seed=3)])
    np.testing.assert_array_equal(idx, again)
    kept = list(fs.batches("flat_cls", batch_size=6, drop_last=True, shuffle=False, episodes=[0]))
    assert [b["index"].tolist() for b in kept] == [list(range(6))]


def test_missing_feature_set_lists_present_ones(store):
    fs = FeatureStore(store)
    with pytest.raises(LoaderError, match=r"background/score.*disabled.*Present: flat_cls, flat_pool, soft"):
        fs.episodes("background/score")
    with pytest.raises(LoaderError, match=r"'nope'.*no such feature set.*Present: .*soft"):
        fs.torch_dataset("nope")
    with pytest.raises(LoaderError, match=r"odin.*odin/labels"):
        fs.batches("odin").__next__()
    with pytest.raises(LoaderError, match=r"episodes \[7\] are not in the store"):
        fs.torch_dataset("soft", episodes=[7])


def test_stage_disabled_in_the_last_run_is_not_present(store_copy):
    features("tiny", store_copy, ["flat_cls.enabled=false"])
    assert (store_copy / "flat_cls" / "vector").exists()  # still on disk, but not current
    fs = FeatureStore(store_copy)
    assert "flat_cls" not in fs.feature_sets() and "soft" in fs.feature_sets()
    with pytest.raises(LoaderError, match=r"flat_cls.*disabled"):
        fs.episodes("flat_cls")


def test_not_a_store_and_wrong_schema(tmp_path, store_copy):
    with pytest.raises(LoaderError, match="no feature store"):
        FeatureStore(tmp_path / "none.zarr")
    g = zarr.open_group(str(store_copy), mode="a")
    g.attrs["schema_version"] = 999
    with pytest.raises(Exception, match="schema version 999"):
        FeatureStore(store_copy)


def test_live_writer_lock_refuses_and_dead_one_is_ignored(store_copy):
    lock = store_copy.with_name(store_copy.name + ".soft") / "lock"
    with (
        StoreLock(lock, "store"),
        pytest.raises(StoreBusyError, match=rf"being written by pid {os.getpid()}"),
    ):
        FeatureStore(store_copy)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    lock.write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname(), "started": 0}))
    assert FeatureStore(store_copy).episodes("soft")[0].features.shape[0] == 10


def test_publish_after_open_raises_instead_of_mixing_versions(store_copy):
    fs = FeatureStore(store_copy)
    cls_ds, soft_ds = fs.torch_dataset("flat_cls"), fs.torch_dataset("soft")
    cls_ds[0], soft_ds[0]
    report = features("tiny", store_copy, only="flat_cls", force=True)  # republishes the flat_cls group only
    assert report.chunks_run("flat_cls") == 5
    with pytest.raises(StoreChangedError, match=r"flat_cls.*republished.*reopen"):
        cls_ds[1]
    with pytest.raises(StoreChangedError):
        next(fs.batches("flat_cls"))
    np.testing.assert_array_equal(soft_ds[1]["feature"].numpy(), raw(store_copy, "bind/vector")[1])
    np.testing.assert_array_equal(
        FeatureStore(store_copy).torch_dataset("flat_cls")[1]["feature"].numpy(),
        raw(store_copy, "flat_cls/vector")[1],
    )


def test_opens_from_another_process(store):
    code = (
        "import sys, numpy as np; from pipeline.consumers.loader import FeatureStore; "
        "fs = FeatureStore(sys.argv[1]); v = np.concatenate([e.features for e in fs.episodes('soft')]); "
        "print(v.shape[0], repr(float(v.astype(np.float64).sum())))"
    )
    out = subprocess.run([sys.executable, "-c", code, str(store)], capture_output=True, text=True, check=True)
    n, total = out.stdout.split()
    assert int(n) == 20 and float(total) == float(raw(store, "bind/vector").astype(np.float64).sum())


# ---- DataLoader workers on an Icechunk store: its I/O threads do not survive fork() ------------------


@pytest.fixture(scope="module")
def tiny_icechunk(tmp_path_factory, tiny_lerobot):
    """The tiny dataset built into a local Icechunk store (shared with other modules). Read it only."""
    return build_tiny_once(tmp_path_factory, tiny_lerobot, "tiny.icechunk")


def every_item(ds, context: str, **kw) -> dict[int, np.ndarray]:
    """Feature row of every item, read by 2 DataLoader workers started by `context`."""
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, num_workers=2, multiprocessing_context=context, timeout=120, **kw
    )
    return {int(i): f for b in loader for i, f in zip(b["index"].numpy(), b["feature"].numpy(), strict=True)}


def test_forked_workers_read_an_icechunk_store_from_the_arrays_read_before_the_fork(tiny_icechunk, store):
    want = raw(store, "bind/vector")
    fs = FeatureStore(tiny_icechunk)
    fs.array("soft")  # this process has used Icechunk before the workers fork
    got = every_item(fs.torch_dataset("soft"), "fork")
    assert sorted(got) == list(range(20))
    for i, row in got.items():
        np.testing.assert_array_equal(row, want[i])


def test_a_forked_worker_that_must_read_icechunk_gets_an_error_naming_the_fix(tiny_icechunk):
    ds = FeatureStore(tiny_icechunk, cache_bytes=0).torch_dataset("soft")  # nothing held in memory
    ds[0]
    with pytest.raises(StoreError, match=r"forked from pid \d+ .*multiprocessing_context='forkserver'"):
        every_item(ds, "fork")


def test_forkserver_workers_read_an_icechunk_store_that_exceeds_the_cache(tiny_icechunk, store):
    want = raw(store, "bind/vector")
    got = every_item(FeatureStore(tiny_icechunk, cache_bytes=0).torch_dataset("soft"), "forkserver")
    assert sorted(got) == list(range(20))
    for i, row in got.items():
        np.testing.assert_array_equal(row, want[i])
