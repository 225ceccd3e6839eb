"""`soft info`: bytes on disk per group and array of a real store, and stage status against this code."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.consumers.store_info import store_info
from pipeline.store import Store

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def _disk(path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def test_sizes_add_up_to_the_files_on_disk(tiny_store, capsys):
    n_frames, groups = store_info(tiny_store)
    assert n_frames == Store(tiny_store).attrs()["n_frames"] > 0
    by_name = {g.name: g for g in groups}
    assert {"frames", "attend", "bind"} <= set(by_name)
    for g in groups:
        assert g.disk_bytes == _disk(tiny_store / g.name), g.name
        if g.stage is not None:
            assert g.status == "current", (g.name, g.status)
    image = next(a for a in by_name["frames"].arrays if a.name == "frames/image")
    assert image.raw_bytes == n_frames * int(np.prod(image.shape[1:])) and image.disk_bytes > 0
    # the default retention (compact) dropped the backbone's tensors, and info says so
    assert set(by_name["attend"].dropped) == {
        "attend/feats",
        "attend/keys",
        "attend/cls_attn",
        "attend/rollout",
    }
    assert main(["info", str(tiny_store)]) == 0
    assert "retention compact: dropped attend/" in capsys.readouterr().out


def test_a_group_built_by_other_code_is_flagged(tiny_store, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    shutil.copytree(tiny_store, store)
    import json

    meta = store / "bind" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["soft_manifest"]["version"] = "0"
    meta.write_text(json.dumps(doc))
    assert main(["info", str(store), "--arrays"]) == 0
    out = capsys.readouterr().out
    assert "stale (built by v0" in out and "attend/grid_shape" in out and "per frame" in out
    assert main(["info", str(tmp_path / "none.zarr")]) == 2
    assert "no store here" in capsys.readouterr().err
