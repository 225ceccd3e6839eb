from pathlib import Path

import numpy as np
import pytest

from pipeline.core.stage import FitContext
from pipeline.engine.config import Config, ConfigError, DatasetEntry
from schemas.specs import spec
from stages.attend import BackboneParams
from stages.attend import Params as AttendParams
from stages.background import (
    STAGE,
    Params,
    backbone_has_cls_attention,
    backgroundness,
    compute,
    fit,
    grow_kept,
    saliency_foreground,
    select_fit_frames,
    summary,
)

GH = GW = 8
N, DK, HEADS = GH * GW, 32, 4


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


PROTOS = _unit(
    np.random.default_rng(100).normal(size=(6, DK))
)  # 0 wall, 1 table, 2 base, 3-4 objects, 5 artifact
BG_LAYOUT = np.ones((GH, GW), np.int64)
BG_LAYOUT[:2] = 0
BG_LAYOUT[6:, :2] = 2


# a second scene: its own wall, table and base, and objects of its own
PROTOS = np.concatenate([PROTOS, _unit(np.random.default_rng(101).normal(size=(5, DK)))])
SCENE_B = {"bg": (6, 7, 8), "objects": (9, 10)}


def _frames(
    n: int, seed: int, n_artifacts: int = 2, bg=(0, 1, 2), object_protos=(3, 4)
) -> tuple[dict, np.ndarray]:
    """Reference-like frames: fixed background layout, two objects at random places.

    CLS attention is high but uneven on objects (so the mass rule misses part of them) and
    highest of all on artifact tokens, whose keys point elsewhere. Returns inputs, object mask.
    """
    rng = np.random.default_rng(seed)
    keys = np.zeros((n, N, DK), np.float32)
    attn = np.zeros((n, HEADS, N), np.float32)
    artifact = np.zeros((n, N), bool)
    objects = np.zeros((n, N), bool)
    for i in range(n):
        ids = np.asarray(bg)[BG_LAYOUT]
        for proto, (h, w) in zip(object_protos, ((2, 2), (2, 3))):
            r, c = rng.integers(2, GH - h), rng.integers(2, GW - w)
            ids[r : r + h, c : c + w] = proto
        ids = ids.ravel()
        obj = np.isin(ids, object_protos)
        art = np.zeros(N, bool)
        art[rng.choice(np.flatnonzero(~obj), size=n_artifacts, replace=False)] = True
        ids = np.where(art, 5, ids)
        keys[i] = 3.0 * (PROTOS[ids] + rng.normal(scale=0.12, size=(N, DK)))
        a = np.where(obj, rng.uniform(0.2, 1.0, (HEADS, N)), rng.uniform(0.0, 0.06, (HEADS, N)))
        a = np.where(art, 4.0, a)
        attn[i] = a / a.sum(axis=1, keepdims=True)
        artifact[i], objects[i] = art, obj
    inputs = {
        "attend/keys": keys.astype(np.float16),
        "attend/cls_attn": attn.astype(np.float16),
        "attend/artifact": artifact,
    }
    return inputs, objects


def _nearest_proto(keys):
    return np.argmax(_unit(keys.astype(np.float32)) @ PROTOS.T, axis=1)


def test_keeps_objects_drops_background_and_artifacts():
    ref, _ = _frames(30, seed=0)
    state = fit(Params(), ref)
    frames, objects = _frames(6, seed=1)
    out = compute(
        Params(), {"attend/keys": frames["attend/keys"], "attend/artifact": frames["attend/artifact"]}, state
    )
    for name, arr in out.items():
        spec(name).check(arr)
    assert out["background/score"].shape == (6, N)
    np.testing.assert_array_equal(out["background/keep"], objects)
    assert (out["background/score"][objects] < 0).all()
    assert (out["background/score"][~objects & ~frames["attend/artifact"]] > 0).all()


def test_a_chunk_scored_at_once_equals_its_frames_scored_alone():
    """compute scores every frame of a chunk in one batched matmul (on the backbone's device)."""
    ref, _ = _frames(30, seed=0)
    state = fit(Params(), ref)
    frames, _ = _frames(5, seed=2)
    keys = frames["attend/keys"]
    batched = compute(Params(device="cpu"), {"attend/keys": keys}, state)["background/score"]
    fg, bg = (state[k].astype(np.float32) for k in ("fg_keys", "bg_keys"))
    fg, bg = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (fg, bg))
    for i in range(keys.shape[0]):
        alone = backgroundness(keys[i], fg, bg, Params().top_k)
        assert alone.shape == (N,)
        np.testing.assert_allclose(batched[i], alone, atol=1e-5)


def test_reference_sets_exclude_artifacts_and_follow_the_vote():
    ref, _ = _frames(30, seed=0)
    state = fit(Params(), ref)
    assert set(_nearest_proto(state["fg_keys"])) == {3, 4}
    assert set(_nearest_proto(state["bg_keys"])) == {0, 1, 2}
    # Per-patch labels alone put the less salient object patches into the background set.
    per_patch = fit(Params(vote_clusters=0), ref)
    assert np.isin(_nearest_proto(per_patch["bg_keys"]), [3, 4]).any()
    assert 5 not in set(_nearest_proto(per_patch["bg_keys"])) | set(_nearest_proto(per_patch["fg_keys"]))


def test_state_is_bounded_and_seeded():
    ref, _ = _frames(30, seed=0)
    a = fit(Params(max_keys=50), ref)
    b = fit(Params(max_keys=50), ref)
    assert a["fg_keys"].shape == (50, DK) and a["bg_keys"].shape == (50, DK)
    np.testing.assert_array_equal(a["bg_keys"], b["bg_keys"])


def test_saliency_heads_and_rules():
    attn = np.zeros((2, 10), np.float32)
    attn[0, :2] = 1.0  # head 0 looks at patches 0-1
    attn[1, 8:] = 1.0  # head 1 at 8-9
    none = np.zeros(10, bool)
    assert set(np.flatnonzero(saliency_foreground(attn, none, Params(heads=(0,))))) == {0, 1}
    assert set(np.flatnonzero(saliency_foreground(attn, none, Params()))) <= {0, 1, 8, 9}
    art = none.copy()
    art[0] = True
    assert not saliency_foreground(attn, art, Params(heads=(0,)))[0]
    mm = saliency_foreground(attn, none, Params(saliency="minmax", saliency_threshold=0.5))
    assert set(np.flatnonzero(mm)) == {0, 1, 8, 9}
    with pytest.raises(ConfigError, match="heads"):
        saliency_foreground(attn, none, Params(heads=(5,)))


def test_fit_without_foreground_is_a_clear_error():
    ref, _ = _frames(3, seed=0, n_artifacts=0)
    ref["attend/cls_attn"] = np.ones_like(ref["attend/cls_attn"])  # a flat map has no salient patch
    with pytest.raises(ValueError, match="no foreground"):
        fit(Params(saliency="minmax"), ref)


def test_wrong_key_width_names_the_cause():
    ref, _ = _frames(5, seed=0)
    state = fit(Params(vote_clusters=0), ref)
    with pytest.raises(ValueError, match="another backbone"):
        compute(Params(), {"attend/keys": np.zeros((1, N, DK + 1), np.float16)}, state)


def _ctx(lengths):
    to = np.cumsum(lengths)
    return FitContext(
        episode_index=np.arange(len(lengths)),
        episode_from=to - np.asarray(lengths),
        episode_to=to,
        n_frames=int(to[-1]),
    )


def test_reference_frames_spread_over_episodes():
    ctx = _ctx([40, 0, 25, 60, 3, 50])
    picks = select_fit_frames(Params(), ctx)
    assert picks.size == 30 and np.unique(picks).size == 30
    ep = np.searchsorted(ctx.episode_to, picks, side="right")
    counts = np.bincount(ep, minlength=6)
    assert counts[1] == 0 and counts[4] == 3  # empty episode none, short episode all it has
    assert counts[[0, 2, 3, 5]].min() >= 6
    # spread in time within an episode, not bunched at its start
    first = picks[ep == 3] - ctx.episode_from[3]
    assert first.min() < 15 and first.max() >= 45
    np.testing.assert_array_equal(picks, select_fit_frames(Params(), ctx))
    assert not np.array_equal(picks, select_fit_frames(Params(seed=1), ctx))


def test_reference_frames_many_episodes_and_few_frames():
    many = _ctx([10] * 100)
    picks = select_fit_frames(Params(), many)
    assert np.unique(np.searchsorted(many.episode_to, picks, side="right")).size == 30
    few = _ctx([4, 5])
    np.testing.assert_array_equal(select_fit_frames(Params(), few), np.arange(9))


def _config(backbone: str) -> Config:
    entry = DatasetEntry(name="t", kind="builtin", settings={}, options={}, file=Path("t.toml"))
    attend = AttendParams(backbone=BackboneParams(name=backbone))
    return Config(dataset=entry, stage_params={"attend": attend, "background": Params()})


def test_enabled_only_with_cls_attention():
    assert backbone_has_cls_attention("dinov2_vits14")
    assert backbone_has_cls_attention("dino_vits8")
    assert not backbone_has_cls_attention("convnext_t")
    assert STAGE.enabled(_config("dinov2_vits14"))
    assert not STAGE.enabled(_config("convnext_t"))


def test_stage_declaration():
    assert STAGE.name == "background"
    assert STAGE.fit is fit and STAGE.select_fit_frames is select_fit_frames
    assert set(STAGE.fit_reads) == {"attend/keys", "attend/cls_attn", "attend/artifact"}
    assert "attend/grid_shape" in STAGE.reads  # grow's 8-neighbourhoods
    for name in STAGE.writes:
        assert spec(name).stage == "background"


def test_otsu_threshold_splits_score_mixtures():
    from stages.background import otsu_threshold

    rng = np.random.default_rng(0)
    for obj_mean, bg_mean, frac in ((-0.02, 0.08, 0.3), (0.01, 0.2, 0.1), (-0.3, 0.1, 0.6)):
        n = 4000
        obj = rng.normal(obj_mean, 0.015, int(frac * n))
        bg = rng.normal(bg_mean, 0.015, n - obj.size)
        t = otsu_threshold(np.concatenate([obj, bg]))
        assert obj_mean < t < bg_mean
        assert (obj <= t).mean() > 0.97 and (bg > t).mean() > 0.97
    assert otsu_threshold(np.full(10, 0.3)) == pytest.approx(0.3)  # no spread: nothing to split


def test_held_out_threshold_adapts_to_the_score_scale():
    """The fitted threshold sits between object and background scores, and is stored in the state;
    the fixed rule keeps the configured value."""
    ref, _ = _frames(30, seed=0)
    state = fit(Params(), ref)
    frames, objects = _frames(6, seed=1)
    inputs = {"attend/keys": frames["attend/keys"], "attend/artifact": frames["attend/artifact"]}
    score = compute(Params(threshold_rule="fixed"), inputs, state)["background/score"]
    t = float(state["threshold"][0])
    valid = ~frames["attend/artifact"]
    assert score[objects & valid].max() <= t < score[~objects & valid].min()
    keep = compute(Params(), inputs, state)["background/keep"]
    assert keep[objects].mean() > 0.95 and keep[~objects].mean() < 0.05
    fixed = fit(Params(threshold_rule="fixed", threshold=-0.5), ref)
    assert float(fixed["threshold"][0]) == -0.5
    assert not compute(Params(threshold_rule="fixed"), inputs, fixed)["background/keep"].any()
    with pytest.raises(ConfigError, match="threshold_rule"):
        Params(threshold_rule="median")


def test_summary_reports_threshold_and_fraction_kept():
    from stages.background import summary

    keep = np.zeros((4, 10), bool)
    keep[:, :3] = True
    keep[0, :] = True
    line = summary({"background/keep": keep, "background/fit/threshold": np.array([0.051], np.float32)})
    assert "threshold +0.051" in line and "kept 47.5% of patches" in line


def _two_scenes(n: int, seed: int, b_table_like_a_object: bool = True) -> tuple[dict, np.ndarray]:
    """Frames of scene A then scene B, whose table looks like one of A's objects."""
    b = dict(SCENE_B, bg=(6, 3, 8)) if b_table_like_a_object else SCENE_B
    a_in, a_obj = _frames(n, seed)
    b_in, b_obj = _frames(n, seed + 1000, bg=b["bg"], object_protos=b["objects"])
    return {k: np.concatenate([a_in[k], b_in[k]]) for k in a_in}, np.concatenate([a_obj, b_obj])


def test_scene_grouping_separates_two_scenes_and_scores_each_against_its_own():
    ref, _ = _two_scenes(12, seed=0)
    state = fit(Params(), ref)
    np.testing.assert_array_equal(state["reference_scene"], np.repeat([0, 1], 12))
    assert state["threshold"].shape == (2,) and state["reference_descriptors"].shape == (24, DK)
    frames, objects = _two_scenes(4, seed=7)
    inputs = {"attend/keys": frames["attend/keys"], "attend/artifact": frames["attend/artifact"]}
    out = compute(Params(), inputs, state)
    np.testing.assert_array_equal(out["background/scene"], np.repeat([0, 1], 4))
    assert (out["background/keep"] != objects).mean() < 0.01
    # A's object that looks like B's table: kept against A's own background, lost against one
    # background for both scenes
    look_alike = np.zeros_like(objects)
    look_alike[:4] = _nearest_proto(frames["attend/keys"][:4].reshape(-1, DK)).reshape(4, N) == 3
    one = compute(Params(max_scenes=1), inputs, fit(Params(max_scenes=1), ref))
    assert out["background/keep"][look_alike].mean() >= 0.9
    assert one["background/keep"][look_alike].mean() <= 0.7
    line = summary({**out, "background/fit/threshold": state["threshold"]})
    assert line.startswith("2 scenes") and "scene 1: 4 frames" in line


def test_one_scene_stays_one_scene():
    ref, _ = _frames(30, seed=0)
    state = fit(Params(), ref)
    assert state["threshold"].shape == (1,) and (state["reference_scene"] == 0).all()


def test_grow_joins_weak_patches_that_touch_a_kept_one_and_leaves_stray_ones_out():
    strong = np.zeros((1, 5, 5), bool)
    weak = np.zeros((1, 5, 5), bool)
    strong[0, 1, 1] = True
    weak[0, 1, 2] = weak[0, 2, 3] = True  # a chain: (1,2) touches the kept patch, (2,3) touches (1,2)
    weak[0, 4, 0] = True  # touches nothing kept
    out = grow_kept(strong.reshape(1, -1), weak.reshape(1, -1), (5, 5)).reshape(5, 5)
    assert out[1, 1] and out[1, 2] and out[2, 3]
    assert not out[4, 0] and out.sum() == 3
    # nothing kept, nothing grown
    assert not grow_kept(np.zeros((1, 25), bool), weak.reshape(1, -1), (5, 5)).any()


def test_grow_keeps_an_objects_edge_that_scores_between_object_and_table():
    """Edge patches half object, half table: below the background median but above the threshold.
    grow=0 drops them; grow keeps those next to the object, never a table patch that looks the same
    but lies apart, and leaves the rest of the frame as it was."""
    ref, _ = _frames(30, seed=0)
    state = fit(Params(), ref)
    assert state["background_median"].shape == (1,) and state["background_median"][0] > state["threshold"][0]
    frames, objects = _frames(2, seed=1, n_artifacts=0)
    keys = frames["attend/keys"].astype(np.float32)
    obj = objects[0].reshape(GH, GW)
    rows, cols = np.nonzero(obj)
    edge = (rows.min() - 1, cols.min())  # above the object: a table (or wall) patch it touches
    import scipy.ndimage as ndi

    near = ndi.binary_dilation(obj, structure=np.ones((3, 3)), iterations=2)
    far = tuple(int(v) for v in np.argwhere(~near & (BG_LAYOUT == 1))[-1])  # table, 2+ patches apart
    mix = _unit(0.5 * _unit(keys[0, obj.reshape(-1)].mean(0)) + 0.5 * PROTOS[1])
    for r, c in (edge, far):
        keys[0, r * GW + c] = 3.0 * mix
    inputs = {"attend/keys": keys.astype(np.float16), "attend/grid_shape": np.array([[GH, GW]] * 2, np.int16)}
    plain = compute(Params(), inputs, state)
    score = plain["background/score"][0].reshape(GH, GW)
    t, m = float(state["threshold"][0]), float(state["background_median"][0])
    assert t < score[edge] < m and t < score[far] < m  # the mixed patches sit between the two
    # reach just past the mixed patches: the table's own patches stay above it
    grow = (max(score[edge], score[far]) + 1e-3 - t) / (m - t)
    table = ~obj & ~np.isin(np.arange(N).reshape(GH, GW), [edge[0] * GW + edge[1], far[0] * GW + far[1]])
    assert (score[table] > t + grow * (m - t)).all()
    grown = compute(Params(grow=grow), inputs, state)["background/keep"][0].reshape(GH, GW)
    kept = plain["background/keep"][0].reshape(GH, GW)
    assert not kept[edge] and grown[edge] and not grown[far]
    changed = grown != kept
    assert changed[edge] and changed.sum() <= 1 + (obj.sum() // 2)  # the edge, and weak object patches
    np.testing.assert_array_equal(
        compute(Params(grow=grow), inputs, state)["background/keep"][1], plain["background/keep"][1]
    )


def test_grow_outside_zero_to_one_is_refused():
    with pytest.raises(ConfigError, match="background.grow"):
        Params(grow=1.5)
