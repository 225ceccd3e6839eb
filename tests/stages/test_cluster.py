import dataclasses

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from pipeline.core.errors import ConfigError
from schemas.specs import spec
from stages.cluster import STAGE, Params, compute

GH = GW = 16
N = GH * GW


def _scene(seed: int = 0) -> np.ndarray:
    """(GH, GW) ground-truth ids: three rectangles on background 0."""
    gt = np.zeros((GH, GW), np.int64)
    gt[2:6, 2:7] = 1
    gt[9:14, 3:8] = 2
    gt[4:12, 10:14] = 3
    return gt


def _rollout(gt: np.ndarray, seed: int) -> np.ndarray:
    """Rollout-like (N, N): strong within objects, weak noise elsewhere, heavy diagonal."""
    rng = np.random.default_rng(seed)
    g = gt.ravel()
    r = (g[:, None] == g[None, :]) * rng.uniform(0.5, 1.0, (N, N)) + 0.1 * rng.random((N, N))
    r = r / r.sum(1, keepdims=True) + 2.0 * np.eye(N)  # (A + I)-like self mass
    return r.astype(np.float16)


def _inputs(rollouts, keep=None, episode=4, first_frame=10):
    f = len(rollouts)
    out = {
        "attend/rollout": np.stack(rollouts),
        "attend/grid_shape": np.tile(np.array([GH, GW], np.int16), (f, 1)),
        "frames/episode_index": np.full(f, episode, np.int64),
        "frames/frame_index": np.arange(first_frame, first_frame + f, dtype=np.int64),
    }
    if keep is not None:
        out["background/keep"] = np.stack(keep)
    return out


def test_recovers_objects_over_kept_patches():
    gt = _scene()
    keep = gt.ravel() > 0
    out = compute(Params(), _inputs([_rollout(gt, 0), _rollout(gt, 1)], [keep, keep]), {})
    for name, arr in out.items():
        spec(name).check(arr)
    labels = out["cluster/labels"]
    assert labels.shape == (2, GH, GW)
    np.testing.assert_array_equal(out["cluster/n_objects"], [3, 3])
    for lab in labels:
        assert (lab[gt == 0] == 0).all()  # dropped patches are background
        assert adjusted_rand_score(gt.ravel(), lab.ravel()) == 1.0
        sizes = [(lab == k).sum() for k in (1, 2, 3)]
        assert sizes == sorted(sizes, reverse=True)  # labels ordered by area


def test_without_background_stage_every_patch_is_labelled():
    gt = _scene()
    # weight=0: the large, diffuse background block is only separable by its rollout (see docs)
    out = compute(Params(weight=0.0), _inputs([_rollout(gt, 2)]), {})
    lab = out["cluster/labels"][0]
    assert (lab > 0).all()
    assert out["cluster/n_objects"][0] == 4  # background is a cluster of its own (SOFT*)
    assert adjusted_rand_score(gt.ravel(), lab.ravel()) == 1.0


def test_position_term_separates_distant_patches():
    gt = _scene()
    keep = gt.ravel() > 0
    flat = (np.full((N, N), 0.05) + 2.0 * np.eye(N)).astype(np.float16)  # rollout with no structure
    inp = _inputs([flat], [keep])
    dense_sum = Params(affinity="sum", knn_fraction=0.0, k_min=1, split_gap=0)  # the affinity alone
    alone = compute(dataclasses.replace(dense_sum, weight=0.0), inp, {})
    assert alone["cluster/n_objects"][0] == 1
    spatial = compute(dataclasses.replace(dense_sum, weight=1.0, bandwidth=0.2), inp, {})
    assert spatial["cluster/n_objects"][0] == 3
    assert adjusted_rand_score(gt.ravel(), spatial["cluster/labels"][0].ravel()) == 1.0


def test_eigenvalues_stored_and_explain_k():
    gt = _scene()
    keep = gt.ravel() > 0
    out = compute(Params(), _inputs([_rollout(gt, 0)], [keep]), {})
    ev = out["cluster/eigvals"][0]
    spec("cluster/eigvals").check(out["cluster/eigvals"])
    assert ev.shape == (Params().k_max + 1,)
    assert np.all(np.diff(ev) >= -1e-6)  # ascending
    gaps = np.diff(ev)[Params().k_min - 1 :]
    assert int(np.argmax(gaps)) + Params().k_min == out["cluster/n_objects"][0] == 3


def test_sum_affinity_is_the_papers_and_also_recovers_objects():
    gt = _scene()
    keep = gt.ravel() > 0
    out = compute(Params(affinity="sum"), _inputs([_rollout(gt, 3)], [keep]), {})
    assert adjusted_rand_score(gt.ravel(), out["cluster/labels"][0].ravel()) == 1.0


def test_all_background_gives_zero_objects():
    gt = _scene()
    out = compute(Params(), _inputs([_rollout(gt, 0)], [np.zeros(N, bool)]), {})
    assert out["cluster/n_objects"][0] == 0
    assert not out["cluster/labels"].any()


def test_small_cluster_merged_or_dropped():
    gt = _scene()
    gt[14, 14:16] = 4  # a two-patch object, below min_area
    keep = gt.ravel() > 0
    inp = _inputs([_rollout(gt, 5)], [keep])
    # tiny sets are not separable by the eigengap itself (nor next to S), so force k and drop S
    p = Params(min_area=3 / N, k_min=4, k_max=4, weight=0.0)
    merged = compute(p, inp, {})
    assert merged["cluster/n_objects"][0] == 3
    assert merged["cluster/labels"][0][14, 14] > 0
    dropped = compute(dataclasses.replace(p, small="drop"), inp, {})
    assert dropped["cluster/n_objects"][0] == 3
    assert dropped["cluster/labels"][0][14, 14] == 0
    # without the threshold the single patch is its own object
    assert compute(dataclasses.replace(p, min_area=0.0), inp, {})["cluster/n_objects"][0] == 4


def test_single_kept_patch():
    gt = _scene()
    keep = np.zeros(N, bool)
    keep[40] = True
    out = compute(Params(min_area=0.0), _inputs([_rollout(gt, 0)], [keep]), {})
    assert out["cluster/n_objects"][0] == 1
    assert out["cluster/labels"][0].ravel()[40] == 1


def test_nan_rollout_names_episode_and_frame():
    gt = _scene()
    bad = _rollout(gt, 1)
    bad[3, 7] = np.nan
    with pytest.raises(ValueError, match=r"episode 4 frame 11"):
        compute(Params(), _inputs([_rollout(gt, 0), bad]), {})


def test_grid_mismatch_is_an_error():
    inp = _inputs([_rollout(_scene(), 0)])
    inp["attend/grid_shape"] = np.array([[8, 8]], np.int16)
    with pytest.raises(ValueError, match="grid_shape"):
        compute(Params(), inp, {})


def test_k_bounds_validated_early():
    with pytest.raises(ConfigError, match="k_min"):
        Params(k_min=5, k_max=3)
    with pytest.raises(ConfigError, match="int8"):
        Params(k_max=200)
    with pytest.raises(ConfigError, match="knn_fraction"):
        Params(knn_fraction=1.5)
    with pytest.raises(ConfigError, match="affinity"):
        Params(affinity="product")


def test_deterministic_given_seed():
    gt = _scene()
    inp = _inputs([_rollout(gt, 9)], [np.ones(N, bool)])
    a = compute(Params(seed=3), inp, {})["cluster/labels"]
    b = compute(Params(seed=3), inp, {})["cluster/labels"]
    np.testing.assert_array_equal(a, b)


def test_stage_declaration():
    assert STAGE.name == "cluster"
    assert "background/keep" in STAGE.optional_reads
    assert {"frames/frame_index", "frames/episode_index"} <= set(STAGE.reads)
    for name in STAGE.writes:
        assert spec(name).stage == "cluster"


def test_without_rollout_features_give_the_affinity():
    """SOFT* (no attention): two groups of patches with orthogonal features become two clusters."""
    from stages.cluster import STAGE as CLUSTER
    from stages.cluster import Params as ClusterParams

    gh, gw, d = 4, 4, 8
    feats = np.zeros((1, gh * gw, d), np.float16)
    feats[0, : gh * gw // 2, 0] = 1.0  # top half
    feats[0, gh * gw // 2 :, 1] = 1.0  # bottom half
    inputs = {
        "attend/feats": feats,
        "attend/grid_shape": np.array([[gh, gw]], np.int16),
        "frames/episode_index": np.zeros(1, np.int64),
        "frames/frame_index": np.zeros(1, np.int64),
    }
    out = CLUSTER.compute(ClusterParams(k_min=1, k_max=4, weight=0.0), inputs, {})
    labels = out["cluster/labels"][0]
    assert out["cluster/n_objects"][0] == 2
    assert len(set(labels[:2].ravel())) == 1 and len(set(labels[2:].ravel())) == 1
    assert labels[0, 0] != labels[3, 0]


def test_torch_backend_gives_the_numpy_labels():
    """The batched tensor path (as on a GPU, here with device cpu) against the per-frame numpy one."""
    gts = [_scene(), np.flipud(_scene()).copy(), np.zeros((GH, GW), np.int64)]
    gts[2][:, 8:] = 1
    keeps = [gts[0].ravel() > 0, np.ones(N, bool), gts[2].ravel() >= 0]
    keeps[2][:40] = False
    inputs = _inputs(
        [_rollout(g, i) for i, g in enumerate(gts)] + [_rollout(gts[0], 9)], [*keeps, np.zeros(N, bool)]
    )
    # "sum" adds float16 rollout entries, whose ties the two kNN selections (argpartition, topk)
    # break differently: the graphs then differ by a few edges and eigenvalues by ~1e-3.
    for extra, atol in (
        ({}, 1e-5),
        ({"affinity": "sum"}, 3e-3),
        ({"weight": 0.5}, 1e-5),
        ({"knn_fraction": 0.0}, 1e-5),
    ):
        ref = compute(Params(backend="numpy", **extra), inputs, {})
        ours = compute(Params(backend="torch", device="cpu", **extra), inputs, {})
        np.testing.assert_array_equal(ours["cluster/labels"], ref["cluster/labels"])
        np.testing.assert_array_equal(ours["cluster/n_objects"], ref["cluster/n_objects"])
        np.testing.assert_allclose(ours["cluster/eigvals"], ref["cluster/eigvals"], atol=atol)
    assert ref["cluster/n_objects"][3] == 0  # nothing kept


def _twins_scene() -> np.ndarray:
    """Two identical objects far apart (one id: the rollout cannot tell them apart) and a third."""
    gt = np.zeros((GH, GW), np.int64)
    gt[2:6, 1:5] = 1
    gt[2:6, 11:15] = 1  # the twin, six patches to the right
    gt[10:15, 5:11] = 2
    return gt


def test_two_identical_objects_far_apart_get_two_segments():
    gt = _twins_scene()
    keep = gt.ravel() > 0
    lab = compute(Params(), _inputs([_rollout(gt, 3)], [keep]), {})["cluster/labels"][0]
    left, right, other = lab[2:6, 1:5], lab[2:6, 11:15], lab[10:15, 5:11]
    for part in (left, right, other):
        assert len(np.unique(part)) == 1 and part.flat[0] > 0
    assert len({left.flat[0], right.flat[0], other.flat[0]}) == 3
    # split_gap=0 is the rollout's own grouping: the twins are one segment
    merged = compute(Params(split_gap=0), _inputs([_rollout(gt, 3)], [keep]), {})["cluster/labels"][0]
    assert merged[3, 2] == merged[3, 12]


def test_connected_and_barely_broken_objects_are_not_split():
    gt = np.zeros((GH, GW), np.int64)
    gt[2:12, 2:4] = 1  # an L: one object, connected
    gt[10:12, 2:10] = 1
    gt[2:6, 12:15] = 2  # cut by a one-patch occluder at row 6
    gt[7:11, 12:15] = 2
    keep = gt.ravel() > 0
    lab = compute(Params(), _inputs([_rollout(gt, 4)], [keep]), {})["cluster/labels"][0]
    assert adjusted_rand_score(gt[gt > 0], lab[gt > 0]) == 1.0
    assert (
        compute(Params(split_gap=1), _inputs([_rollout(gt, 4)], [keep]), {})["cluster/labels"][0].max() == 3
    )


def test_split_gap_must_not_be_negative():
    with pytest.raises(ConfigError, match="split_gap"):
        Params(split_gap=-1)


def test_motion_separates_a_still_object_from_the_moving_one_the_rollout_merges():
    # The rollout sees one object (a gripper over a cube: one block of ids); motion says the
    # left part moves and the right part stays put.
    gt = np.zeros((GH, GW), np.int64)
    gt[4:12, 3:13] = 1
    keep = gt.ravel() > 0
    moving = np.zeros((GH, GW), np.float16)
    moving[4:12, 3:8] = 1.0
    moving[gt == 0] = 0.3  # background patches are never kept: their value must not matter
    inputs = _inputs([_rollout(gt, 0)], [keep])
    still = moving.ravel()[keep] == 0
    without = compute(Params(), inputs, {})["cluster/labels"][0].ravel()[keep]
    assert len(set(without[still]) & set(without[~still])) > 0  # the rollout alone mixes them
    with_motion = compute(Params(motion_cut=0.1), {**inputs, "motion/moving": moving.reshape(1, -1)}, {})
    lab = with_motion["cluster/labels"][0].ravel()[keep]
    assert adjusted_rand_score(still, lab) == 1.0
    ignored = compute(Params(motion_cut=1.0), {**inputs, "motion/moving": moving.reshape(1, -1)}, {})
    np.testing.assert_array_equal(ignored["cluster/labels"][0].ravel()[keep], without)


def test_motion_never_joins_and_a_frame_without_a_cue_is_clustered_as_without_motion():
    gt = _scene()
    keep = gt.ravel() > 0
    inputs = _inputs([_rollout(gt, 0), _rollout(gt, 1)], [keep, keep])
    moving = np.ones((2, N), np.float16)  # everything moves: no pair is separated
    moving[1] = np.nan  # no cue in frame 1
    plain = compute(Params(), inputs, {})["cluster/labels"]
    moved = compute(Params(motion_cut=0.0), {**inputs, "motion/moving": moving}, {})["cluster/labels"]
    np.testing.assert_array_equal(moved, plain)


def test_motion_cut_out_of_range_is_a_config_error():
    with pytest.raises(ConfigError, match="motion_cut"):
        Params(motion_cut=1.5)


def test_cluster_uses_motion_only_with_a_cut_and_so_does_its_fingerprint():
    """`uses_optional`: at motion_cut 1 (the default; compute ignores the cue, test above) turning
    motion on leaves cluster's fingerprint, and so everything built on it, as it was; with a cut,
    motion is upstream."""
    from pathlib import Path

    from pipeline.engine.config import Config, DatasetEntry, RunParams
    from pipeline.engine.planner import PublishedState, plan
    from pipeline.engine.registry import all_stages
    from stages.motion import Params as MotionParams

    assert "motion/moving" not in STAGE.optional_used(Params())
    assert STAGE.optional_used(Params(motion_cut=0.5)) == STAGE.optional_reads
    stages = all_stages()

    def fingerprints(motion: bool, cut: float) -> dict[str, str]:
        params = {s.name: s.params() for s in stages}
        params["motion"], params["cluster"] = MotionParams(enabled=motion), Params(motion_cut=cut)
        config = Config(DatasetEntry("toy", "lerobot", {}, {}, Path("toy.toml")), params, RunParams())
        plans = plan(stages, config, PublishedState(), {"source": {}, "code": {}}, 100)
        return {p.stage.name: p.fingerprint for p in plans}

    for cut, moved in ((1.0, False), (0.5, True)):
        off, on = fingerprints(False, cut), fingerprints(True, cut)
        for name in ("cluster", "refine", "describe", "bind"):
            assert (on[name] != off[name]) is moved, (cut, name)
