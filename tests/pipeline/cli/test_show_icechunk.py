"""`soft show masks` and `soft show report` on an Icechunk store (a local .icechunk repository, and
S3 on moto's server): the same pictures as from the directory store, outputs named after the store."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_data import build_tiny_once, moto_s3
from PIL import Image

from pipeline.store import open_store

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


@pytest.fixture(scope="module")
def tiny_icechunk(tmp_path_factory, tiny_lerobot):
    """The tiny store built into a local Icechunk repository, once per session. Read it only."""
    return build_tiny_once(tmp_path_factory, tiny_lerobot, "tiny.icechunk")


def pixels(folder) -> dict[str, np.ndarray]:
    return {p.name: np.asarray(Image.open(p)) for p in sorted(folder.glob("frame_*.png"))}


def test_show_on_a_local_icechunk_store_draws_the_directory_stores_pictures(
    soft, tiny_store, tiny_icechunk, tmp_path
):
    for store, out in ((tiny_store, tmp_path / "dir"), (tiny_icechunk, tmp_path / "ice")):
        r = soft("show", "masks", "--store", store, "--frames", "0,7,19", "--out", out / "masks")
        assert r.code == 0, r.err
        r = soft("show", "report", "--store", store, "--out", out / "report")
        assert r.code == 0, r.err
        assert r.out.strip() == str(out / "report" / "index.html")
    for sub in ("masks", "report"):
        ice, plain = pixels(tmp_path / "ice" / sub), pixels(tmp_path / "dir" / sub)
        assert ice.keys() == plain.keys() and ice, sub
        for name in plain:
            np.testing.assert_array_equal(ice[name], plain[name], err_msg=f"{sub}/{name}")
    index = (tmp_path / "ice" / "report" / "index.html").read_text()
    assert "<h1>tiny.icechunk</h1>" in index
    assert f"snapshot {open_store(tiny_icechunk).snapshot_id}" in index
    # without --out: beside the store, named after it
    r = soft("show", "masks", "--store", tiny_icechunk, "--frames", "3")
    assert r.code == 0, r.err
    assert r.out.split() == [str(tiny_icechunk.with_name("tiny_masks") / "frame_000003.png")]


def test_show_on_an_s3_store_writes_into_the_current_folder(soft, tiny_store, monkeypatch, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    with moto_s3(monkeypatch, tmp_path) as bucket:
        url = f"s3://{bucket}/stores/tiny"
        assert soft("import-zarr", tiny_store, url).code == 0
        monkeypatch.chdir(work)
        r = soft("show", "report", "--store", url)
        assert r.code == 0, r.err
        assert r.out.strip() == "tiny.report/index.html"
        assert "<h1>tiny</h1>" in (work / "tiny.report" / "index.html").read_text()
        r = soft("show", "masks", "--store", url, "--frames", "0,7")
        assert r.code == 0, r.err
        assert sorted(p.name for p in (work / "tiny_masks").iterdir()) == [
            "frame_000000.png",
            "frame_000007.png",
        ]
        r = soft("show", "masks", "--store", f"s3://{bucket}/stores/none", "--frames", "0")
        assert r.code != 0 and f"s3://{bucket}/stores/none" in r.err
