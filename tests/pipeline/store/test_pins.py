"""A reader's pins on a real zarr directory store: a group swapped in after pinning is named, a
group not pinned is not checked, a live writer's lock refuses the pin, and an Icechunk store's pin
(its snapshot) has nothing to check."""

from __future__ import annotations

import os
import pickle
import shutil

import numpy as np
import pytest
import zarr

from pipeline.store import Store
from pipeline.store.lock import StoreLock
from pipeline.store.pins import StoreBusyError, StoreChangedError
from pipeline.store.versioned import VersionedStore


def _group(root, name: str, value: int) -> None:
    g = zarr.open_group(str(root), mode="a", zarr_format=3).require_group(name)
    g.create_array("x", data=np.full(4, value, np.int16), overwrite=True)


@pytest.fixture
def store(tmp_path) -> Store:
    path = tmp_path / "s.zarr"
    for name, value in (("frames", 1), ("bind", 2), ("flat_cls", 3)):
        _group(path, name, value)
    return Store(path)


def _republish(store: Store, name: str, value: int) -> None:
    """What a publish does to a directory store: a new group folder swapped in for the old one."""
    new = store.path.with_name("new.zarr")
    _group(new, name, value)
    shutil.rmtree(store.path / name)
    os.replace(new / name, store.path / name)


def test_a_group_republished_after_pinning_is_named_and_others_are_not_checked(store):
    pins = store.pin()
    assert set(pins.groups) == {"frames", "bind", "flat_cls"}
    pins.check()
    _republish(store, "flat_cls", 9)
    with pytest.raises(StoreChangedError, match=r"s\.zarr: group\(s\) flat_cls were republished"):
        pins.check()
    pins.only(["frames", "bind"]).check()  # a reader of bind and frames is not disturbed
    with pytest.raises(StoreChangedError, match="flat_cls"):
        pickle.loads(pickle.dumps(pins.only(["flat_cls"]))).check()  # as a DataLoader worker sees it


def test_a_removed_group_counts_as_changed(store):
    pins = store.pin()
    shutil.rmtree(store.path / "bind")
    with pytest.raises(StoreChangedError, match="bind"):
        pins.check()


def test_a_live_writer_refuses_the_pin(store):
    with StoreLock(store.work / "lock", "store"), pytest.raises(StoreBusyError, match=rf"pid {os.getpid()}"):
        store.pin()
    assert store.pin().groups  # the lock released: the pin is taken


def test_an_icechunk_snapshot_is_its_own_pin(tmp_path):
    pins = VersionedStore(tmp_path / "s.icechunk").pin()
    assert pins.groups == {}
    pins.check()
