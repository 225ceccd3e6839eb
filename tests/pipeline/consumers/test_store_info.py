"""`soft info`: bytes on disk per group and array of a real store, and stage status against this code."""

from __future__ import annotations

import json
import os
import re
import shutil

import pytest
from fixtures_data import build_tiny_once, moto_s3

from pipeline.cli import main
from pipeline.consumers.store_info import store_info
from pipeline.store import Store, open_store

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def _files_bytes(top) -> int:
    """A second count of what a folder holds on disk (os.walk and lstat, `du --apparent-size` style)."""
    total = 0
    for folder, _, files in os.walk(top):
        total += sum(os.lstat(os.path.join(folder, f)).st_size for f in files)
    return total


def test_sizes_add_up_to_the_files_on_disk(tiny_store, capsys):
    n_frames, groups = store_info(tiny_store)
    # tiny_lerobot: 2 episodes of 10 frames, ingested at 56 px (fixtures_data.FAST_STORE)
    assert n_frames == Store(tiny_store).attrs()["n_frames"] == 20
    by_name = {g.name: g for g in groups}
    assert {"frames", "attend", "bind"} <= set(by_name)
    for g in groups:
        folder = tiny_store / g.name
        assert g.disk_bytes == _files_bytes(folder), g.name
        # a group is its arrays (stage fits included) plus its own metadata
        assert g.disk_bytes == sum(a.disk_bytes for a in g.arrays) + (folder / "zarr.json").stat().st_size
        for a in g.arrays:
            sub = a.name.split("/", 1)[1].removesuffix("/*")
            assert a.disk_bytes == _files_bytes(folder / sub) > 0, a.name
        if g.stage is not None:
            assert g.status == "current", (g.name, g.status)
    image = next(a for a in by_name["frames"].arrays if a.name == "frames/image")
    assert image.shape == (20, 56, 56, 3) and image.dtype == "uint8"
    assert image.raw_bytes == 20 * 56 * 56 * 3
    token = next(a for a in by_name["attend"].arrays if a.name == "attend/cls_token")
    assert token.raw_bytes == 20 * 384 * 4  # float32 ViT-S CLS tokens
    # the default retention (compact) dropped the backbone's tensors, and info says so
    assert set(by_name["attend"].dropped) == {
        "attend/feats",
        "attend/keys",
        "attend/cls_attn",
        "attend/rollout",
    }
    assert not any((tiny_store / name).exists() for name in by_name["attend"].dropped)
    assert main(["info", str(tiny_store)]) == 0
    out = capsys.readouterr().out
    assert "retention compact: dropped attend/" in out
    total = sum(_files_bytes(tiny_store / g.name) for g in groups)
    shown = re.search(r": 20 frames, ([\d.]+) (B|KB|MB) on disk", out)
    assert shown, out
    unit = {"B": 1, "KB": 2**10, "MB": 2**20}[shown[2]]
    assert float(shown[1]) * unit == pytest.approx(total, abs=0.05 * unit)  # printed to 0.1 of its unit


def test_sizes_follow_the_bytes_written(tiny_store, tmp_path):
    """Known answers: a file of 12345 bytes added to bind's fit folder, a chunk of frames/image cut to 7."""
    store = tmp_path / "s.zarr"
    shutil.copytree(tiny_store, store)
    _, before = store_info(store)
    (store / "bind" / "fit" / "extra.bin").write_bytes(b"x" * 12345)
    chunk = next(
        p for p in sorted((store / "frames" / "image").rglob("*")) if p.is_file() and p.name != "zarr.json"
    )
    cut = chunk.stat().st_size - 7
    chunk.write_bytes(b"0123456")
    _, after = store_info(store)
    old = {g.name: g for g in before}
    new = {g.name: g for g in after}
    want = {name: g.disk_bytes for name, g in old.items()}
    want["bind"] += 12345
    want["frames"] -= cut
    assert {name: g.disk_bytes for name, g in new.items()} == want
    arrays = {a.name: a.disk_bytes for g in new.values() for a in g.arrays}
    assert arrays["bind/fit/*"] == {a.name: a.disk_bytes for a in old["bind"].arrays}["bind/fit/*"] + 12345
    assert (
        arrays["frames/image"] == {a.name: a.disk_bytes for a in old["frames"].arrays}["frames/image"] - cut
    )


def test_a_group_built_by_other_code_is_flagged(tiny_store, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    shutil.copytree(tiny_store, store)

    meta = store / "bind" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["soft_manifest"]["version"] = "0"
    meta.write_text(json.dumps(doc))
    assert main(["info", str(store), "--arrays"]) == 0
    out = capsys.readouterr().out
    assert "stale (built by v0" in out and "attend/grid_shape" in out and "per frame" in out
    assert main(["info", str(tmp_path / "none.zarr")]) == 2
    assert "no store here" in capsys.readouterr().err


# ---- an Icechunk store (local .icechunk, S3 on moto's server) -----------------------------------------


@pytest.fixture(scope="module")
def tiny_icechunk(tmp_path_factory, tiny_lerobot):
    """The tiny store built into a local Icechunk repository, once per session. Read it only."""
    return build_tiny_once(tmp_path_factory, tiny_lerobot, "tiny.icechunk")


def _described(groups) -> dict:
    """What `soft info` says of each group and array, sizes included."""
    return {
        g.name: (
            g.stage,
            g.status,
            g.disk_bytes,
            sorted(g.dropped),
            [(a.name, a.shape, a.dtype, a.chunks, a.codec, a.disk_bytes, a.raw_bytes) for a in g.arrays],
        )
        for g in groups
    }


def test_an_icechunk_store_reports_the_groups_arrays_and_sizes_of_the_directory_store(
    tiny_store, tiny_icechunk, capsys
):
    """Both stores hold the same chunks (same data, same codecs) and the same zarr.json documents,
    so Icechunk's manifests give every group and array the bytes the directory's files have."""
    n_dir, dir_groups = store_info(tiny_store)
    n_ice, ice_groups = store_info(tiny_icechunk)
    assert n_ice == n_dir == 20
    for g in ice_groups:
        assert g.disk_bytes > 0 and all(a.disk_bytes > 0 for a in g.arrays), g.name
        assert g.disk_bytes > sum(a.disk_bytes for a in g.arrays), g.name  # plus the group's zarr.json
    names = {a.name for g in ice_groups for a in g.arrays}
    assert {"frames/image", "bind/vector", "bind/fit/*", "track/fit/*"} <= names
    assert _described(ice_groups) == _described(dir_groups)

    assert main(["info", str(tiny_store), "--arrays"]) == 0
    dir_out = capsys.readouterr().out
    assert main(["info", str(tiny_icechunk), "--arrays"]) == 0
    ice_out = capsys.readouterr().out
    snapshot = open_store(tiny_icechunk).snapshot_id
    head, _, rest = ice_out.partition("\n")
    assert head.startswith(f"{tiny_icechunk} (snapshot {snapshot}): 20 frames, ")
    assert head.split(": ", 1)[1] == dir_out.partition("\n")[0].split(": ", 1)[1]
    assert rest == dir_out.partition("\n")[2]  # the same table, row for row
    assert "retention compact: dropped attend/" in rest and "bind/fit/*" in rest

    assert main(["info", str(tiny_icechunk), "--snapshot", snapshot]) == 0
    assert f"(snapshot {snapshot})" in capsys.readouterr().out
    assert main(["info", str(tiny_icechunk), "--snapshot", "NOSUCHSNAPSHOT00000"]) == 2
    assert f"store {tiny_icechunk}: no snapshot NOSUCHSNAPSHOT00000" in capsys.readouterr().err
    missing = tiny_icechunk.with_name("none.icechunk")
    assert main(["info", str(missing)]) == 2
    assert f"{missing}: no store here (no Icechunk repository" in capsys.readouterr().err


def test_soft_info_on_s3_says_what_the_local_icechunk_store_says(
    tiny_store, tiny_icechunk, monkeypatch, tmp_path, capsys
):
    with moto_s3(monkeypatch, tmp_path) as bucket:
        url = f"s3://{bucket}/stores/tiny"
        assert main(["import-zarr", str(tiny_store), url]) == 0
        n, groups = store_info(url)
        assert (n, _described(groups)) == (20, _described(store_info(tiny_icechunk)[1]))
        capsys.readouterr()
        assert main(["info", url]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"{url} (snapshot {open_store(url).snapshot_id}): 20 frames, ")
        assert main(["info", f"s3://{bucket}/stores/none"]) == 2
        assert f"s3://{bucket}/stores/none: no store here" in capsys.readouterr().err
