"""SOFT's object discovery end to end on a built-in dataset with the embedded DINOv2 backbone."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from pipeline.engine.config import build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import run
from pipeline.eval.metrics import mean_scores

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def hammer_store(hammer_ds, tmp_path_factory):
    reg = tmp_path_factory.mktemp("reg")
    (reg / "hammer1.toml").write_text(
        f'kind = "lerobot"\nroot = "{hammer_ds}"\nrepo_id = "soft/mw_hammer"\nepisodes = [0]\n'
    )
    mp = pytest.MonkeyPatch()
    mp.setenv("SOFT_DATASETS", str(reg))
    sets = ["refine.enabled=false", "maskcut.enabled=false"]
    config = build_config("hammer1", list(all_stages()), sets)
    store = tmp_path_factory.mktemp("stores") / "hammer1.zarr"
    run(config, store, open_source(config.dataset, progress=False), progress=False, echo=lambda s: None)
    mp.undo()
    return zarr.open_group(str(store), mode="r")


def test_soft_beats_odin_against_ground_truth(hammer_store):
    g = hammer_store
    idx = np.linspace(0, g["frames/image"].shape[0] - 1, 8).astype(int)
    gt = g["ground_truth/masks"].get_orthogonal_selection((idx,))
    soft = mean_scores(gt, g["cluster/labels"].get_orthogonal_selection((idx,)))
    odin = mean_scores(gt, g["odin/labels"].get_orthogonal_selection((idx,)))
    assert soft["fg_ari"] > odin["fg_ari"], (soft, odin)
    assert soft["msc"] > odin["msc"], (soft, odin)


def test_every_frame_gets_objects_and_a_bound_vector(hammer_store):
    g = hammer_store
    n = g["cluster/n_objects"][:]
    assert (n >= 1).all()
    vec = g["bind/vector"][:]
    assert vec.shape[0] == g["frames/image"].shape[0] and np.isfinite(vec).all()
    assert g["bind/present"][:].any(axis=1).all()


def test_torch_crf_gives_pydensecrfs_masks_on_rendered_frames(hammer_store):
    """The tensor mean field (refine.backend=torch, as on a GPU) against pydensecrf on real renders."""
    from stages.refine import Params, compute

    g = hammer_store
    idx = np.linspace(0, g["frames/image"].shape[0] - 1, 4).astype(int)
    inputs = {
        "frames/image": g["frames/image"].get_orthogonal_selection((idx,)),
        "cluster/labels": g["cluster/labels"].get_orthogonal_selection((idx,)),
    }
    ref = compute(Params(backend="pydensecrf"), inputs, {})["refine/masks"]
    ours = compute(Params(backend="torch", device="cpu"), inputs, {})["refine/masks"]
    assert ref.max() > 0
    assert (ours == ref).mean() > 0.9999
