"""Publishing cut short at every rename: the next run leaves the store at one version, never a mix."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from fixtures_data import build_store

import pipeline.store as store_module
from pipeline.consumers.loader import FeatureStore, LoaderError
from pipeline.store import Store

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


class Killed(BaseException):
    """Stands for kill -9: nothing after it runs, no handler catches it."""


def arrays(store) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(store), mode="r")
    return {f"{gn}/{an}": a[...] for gn, grp in g.groups() for an, a in grp.arrays()}


def one_version_per_stage(store: Path) -> None:
    s = Store(store)
    for group in (p.name for p in store.iterdir() if (p / "zarr.json").exists()):
        m = s.manifest(group) or {}
        groups = {a.split("/")[0] for a in m.get("arrays", [])}
        fps = {(s.manifest(g) or {}).get("fingerprint") for g in groups}
        assert fps == {m["fingerprint"]}, (group, groups, fps)


@pytest.mark.parametrize("cut_at", [1, 2, 3, 4])
def test_a_publish_cut_at_any_rename_is_finished_by_the_next_run(registry, tmp_path, cut_at):
    reference = tmp_path / "reference.zarr"
    build_store("tiny", reference, ["ingest.size=48"])
    store = tmp_path / "s.zarr"
    build_store("tiny", store)
    before = arrays(store)

    real_replace = os.replace
    renames = {"n": 0}

    def replace(src, dst):
        if Path(dst).parent == store or Path(src).parent == store:  # a group swapped in or out
            renames["n"] += 1
            if renames["n"] == cut_at:
                raise Killed(f"killed at rename {cut_at}: {src} -> {dst}")
        return real_replace(src, dst)

    with pytest.MonkeyPatch.context() as mp, pytest.raises(Killed):
        mp.setattr(store_module.os, "replace", replace)
        build_store("tiny", store, ["ingest.size=48"])
    assert renames["n"] == cut_at
    # cut there, a group may hold the old build, the new one, or (between its two renames) be absent
    assert before["frames/image"].shape[1] == 56
    # a reader meanwhile gets one version of ingest (the old one) or a clear refusal, never a mix
    try:
        fs = FeatureStore(store)
    except LoaderError as e:
        assert "ingest stage is not current" in str(e)
    else:
        assert fs.frames().size and fs.rows("frames/image", np.array([0])).shape[1] == 56

    report = build_store("tiny", store, ["ingest.size=48"])
    ingest = next(r for r in report.stages if r.stage == "ingest")
    # the build was complete when the kill came: the next run only finishes its publish
    assert (ingest.status, ingest.chunks_run) == ("resumed", 0), report.table()
    one_version_per_stage(store)
    want, got = arrays(reference), arrays(store)
    assert set(got) == set(want)
    for name in want:
        if want[name].dtype.kind in "fc":
            np.testing.assert_allclose(got[name], want[name], atol=1e-3, err_msg=name)
        else:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert all(r.chunks_run == 0 for r in build_store("tiny", store, ["ingest.size=48"]).stages)
    shutil.rmtree(tmp_path / "reference.zarr")


def test_a_rebuild_without_ground_truth_removes_the_old_builds(registry, tmp_path):
    """An earlier build from a source with ground truth left ground_truth/; a rebuild from one
    without it must not leave that group behind under the old fingerprint."""
    import json

    from pipeline.consumers.loader import FeatureStore

    store = tmp_path / "s.zarr"
    build_store("tiny", store)
    gt = store / "ground_truth"
    shutil.copytree(store / "episodes", gt)  # a group on disk, as an earlier build would leave it
    meta = json.loads((gt / "zarr.json").read_text())
    meta["attributes"]["soft_manifest"]["fingerprint"] = "an-earlier-build"
    (gt / "zarr.json").write_text(json.dumps(meta))
    build_store("tiny", store, ["ingest.size=48"])
    assert not gt.exists()
    one_version_per_stage(store)
    assert FeatureStore(store).episodes("soft", state=False)[0].features.shape[0] == 10
