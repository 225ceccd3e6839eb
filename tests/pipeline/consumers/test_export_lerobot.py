"""export-lerobot on stores written by the real runner: LeRobotDataset loads the copy offline, features equal."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import zarr
from fixtures_data import build_store, build_tiny_once, expected_action

from pipeline.cli import main
from pipeline.consumers.export_lerobot import export_lerobot, feature_key
from pipeline.consumers.loader import FeatureStore, LoaderError

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def build(reg, name: str, body: str, store):
    (reg / f"{name}.toml").write_text(body)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(reg))
        build_store(name, store)
    return store


@pytest.fixture(scope="module")
def reg(tmp_path_factory):
    return tmp_path_factory.mktemp("reg")


@pytest.fixture(scope="module")
def store(tiny_store):
    return tiny_store


def load(root, repo_id):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def by_frame(ds, key) -> dict[tuple[int, int], np.ndarray]:
    cols = ds.hf_dataset.with_format("numpy")
    return {
        (int(e), int(f)): np.asarray(v)
        for e, f, v in zip(cols["episode_index"], cols["frame_index"], cols[key], strict=True)
    }


def store_rows(store, name):
    g = zarr.open_group(str(store), mode="r")
    ep, fr, v = g["frames/episode_index"][:], g["frames/frame_index"][:], g[name][:]
    return {(int(e), int(f)): v[i].reshape(-1) for i, (e, f) in enumerate(zip(ep, fr, strict=True))}


def test_export_loads_offline_with_the_stores_features(store, tmp_path):
    out = export_lerobot(store, tmp_path / "out", ["soft", "flat_cls", "describe/slots"])
    ds = load(out, "test/soft_fixture_soft")
    assert ds.meta.total_episodes == 2 and len(ds) == 20
    for feature, name in [
        ("soft", "bind/vector"),
        ("flat_cls", "flat_cls/vector"),
        ("describe/slots", "describe/slots"),
    ]:
        key = feature_key(feature)
        want = store_rows(store, name)
        got = by_frame(ds, key)
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
        assert tuple(ds.meta.features[key]["shape"]) == (want[(0, 0)].size,)
        stats = ds.meta.stats[key]
        np.testing.assert_allclose(stats["mean"], np.mean(list(want.values()), axis=0), rtol=1e-5, atol=1e-6)
    item = ds[12]  # lerobot's own item path: video decoding plus the new features
    assert item["observation.soft"].shape == (want_width := store_rows(store, "bind/vector")[(1, 2)].size,)
    assert want_width > 0 and item["observation.images.front"].shape[0] == 3
    np.testing.assert_allclose(item["action"].numpy(), expected_action(1, 2))


def test_store_of_some_episodes_exports_just_those(tmp_path, tiny_lerobot, reg):
    body = f'kind = "lerobot"\nroot = "{tiny_lerobot}"\nrepo_id = "test/soft_fixture"\nepisodes = [1]\n'
    store = build(reg, "tiny_ep1", body, tmp_path / "ep1.zarr")
    assert FeatureStore(store).episode_ids.tolist() == [1]
    out = export_lerobot(store, tmp_path / "out", ["soft"], repo_id="test/ep1")
    ds = load(out, "test/ep1")
    assert ds.meta.total_episodes == 1 and len(ds) == 10
    got = by_frame(ds, "observation.soft")
    want = store_rows(store, "bind/vector")
    assert sorted(got) == [(0, k) for k in range(10)]  # lerobot renumbers the kept episode to 0
    for k in range(10):
        np.testing.assert_array_equal(got[(0, k)], want[(1, k)])
    np.testing.assert_allclose(ds[3]["action"].numpy(), expected_action(1, 3))
    assert not (tmp_path / "out.soft-tmp").exists()


def test_cli_and_bad_input(store, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["export-lerobot", "--store", str(store), "--out", str(out), "--features", "flat_pool"]) == 0
    assert "observation.flat_pool" in capsys.readouterr().out
    assert "observation.flat_pool" in load(out, "test/soft_fixture_soft").meta.features
    # out exists: refused without --overwrite, replaced with it
    assert main(["export-lerobot", "--store", str(store), "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["export-lerobot", "--store", str(store), "--out", str(out), "--overwrite"]) == 0
    assert "observation.soft" in load(out, "test/soft_fixture_soft").meta.features
    # a feature set the store lacks: the error lists the present ones
    assert (
        main(["export-lerobot", "--store", str(store), "--out", str(tmp_path / "x"), "--features", "odin/x"])
        == 2
    )
    err = capsys.readouterr().err
    assert "odin/x" in err and "Present: flat_cls, flat_pool, soft" in err
    # a store whose source is not a LeRobot dataset
    other = tmp_path / "mcap.zarr"
    shutil.copytree(store, other)
    g = zarr.open_group(str(other), mode="a")
    g.attrs["config"] = {**g.attrs["config"], "dataset": {"name": "log", "kind": "mcap", "path": "/x.mcap"}}
    with pytest.raises(LoaderError, match="needs a store built from a LeRobot dataset.*'mcap'"):
        export_lerobot(other, tmp_path / "y")
    # a source that has moved away
    g.attrs["config"] = {
        **g.attrs["config"],
        "dataset": {"name": "gone", "kind": "lerobot", "root": str(tmp_path / "gone")},
    }
    with pytest.raises(LoaderError, match="not found at"):
        export_lerobot(other, tmp_path / "z")


def test_export_from_an_icechunk_store_writes_the_directory_stores_columns(
    tiny_store, tiny_lerobot, tmp_path_factory, tmp_path
):
    ice = build_tiny_once(tmp_path_factory, tiny_lerobot, "tiny.icechunk")
    features = ["soft", "flat_cls", "describe/slots"]
    from_ice = load(export_lerobot(ice, tmp_path / "ice", features), "test/soft_fixture_soft")
    from_dir = load(export_lerobot(tiny_store, tmp_path / "dir", features), "test/soft_fixture_soft")
    assert len(from_ice) == len(from_dir) == 20
    for feature in features:
        key = feature_key(feature)
        got, want = by_frame(from_ice, key), by_frame(from_dir, key)
        assert got.keys() == want.keys() and len(got) == 20
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{key} {k}")
        assert from_ice.meta.features[key] == from_dir.meta.features[key]
        np.testing.assert_array_equal(from_ice.meta.stats[key]["mean"], from_dir.meta.stats[key]["mean"])
