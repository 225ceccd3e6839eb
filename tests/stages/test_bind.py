import numpy as np
import pytest

from pipeline.core.stage import FitContext
from schemas.specs import spec
from stages.bind import STAGE, BindParams, chroma, compute, fit, select_fit_frames

D, K, GRID = 16, 5, 8


def _objects(n: int, seed: int = 0) -> np.ndarray:
    """n well-separated object prototypes."""
    return np.random.default_rng(seed).normal(scale=5.0, size=(n, D)).astype(np.float32)


def _colours(n: int) -> np.ndarray:
    """n distinct object colours (RGB in [0, 1])."""
    return np.random.default_rng(100).uniform(size=(n, 3)).astype(np.float32)


def _frames(
    protos: np.ndarray,
    n_frames: int,
    seed: int,
    drop: float = 0.0,
    distractor: bool = False,
    colours: np.ndarray | None = None,
):
    """Describe-like arrays: each frame holds noisy prototypes in a random slot order.

    Prototype j has colour `colours[j]` (distinct random ones by default); a distractor a random one.

    Returns the inputs and `ident`: (F, K) prototype id held by each slot (-1 empty, -2 distractor).
    """
    rng = np.random.default_rng(seed)
    colours = _colours(len(protos)) if colours is None else colours
    slots = np.zeros((n_frames, K, D), np.float32)
    colour = np.zeros((n_frames, K, 3), np.float32)
    valid = np.zeros((n_frames, K), bool)
    ident = np.full((n_frames, K), -1)
    labels = np.zeros((n_frames, GRID, GRID), np.int8)  # object j fills row j, columns 0..j; distractor row 7
    for t in range(n_frames):
        ids = [j for j in range(len(protos)) if rng.random() >= drop]
        if distractor:
            ids.append(-2)
        order = rng.permutation(len(ids))
        for s, o in enumerate(order):
            j = ids[o]
            base = protos[j] if j >= 0 else rng.normal(scale=30.0, size=D)
            slots[t, s] = base + rng.normal(scale=0.1, size=D)
            colour[t, s] = np.clip(
                (colours[j] if j >= 0 else rng.uniform(size=3)) + rng.normal(0, 0.01, 3), 0, 1
            )
            valid[t, s] = True
            ident[t, s] = j
            if j >= 0:
                labels[t, j, : j + 1] = s + 1
            else:
                labels[t, GRID - 1, :] = s + 1
    area = valid.astype(np.float32) / K
    inputs = {
        "describe/slots": slots,
        "describe/valid": valid,
        "describe/colour": colour,
        "describe/area": area,
        "cluster/labels": labels,
        "frames/episode_index": np.full(n_frames, 7, np.int64),
    }
    return inputs, ident


def test_fit_recovers_object_means_and_k_star():
    protos = _objects(3)
    inputs, ident = _frames(protos, 20, seed=1)
    state = fit(BindParams(), inputs)
    ref = state["reference"]
    assert ref.shape == (3, D) and ref.dtype == np.float32
    # each reference slot is the mean of one prototype's noisy copies
    dist = np.linalg.norm(ref[:, None] - protos[None], axis=-1)
    assert sorted(dist.argmin(1).tolist()) == [0, 1, 2]
    for b, j in enumerate(dist.argmin(1)):
        np.testing.assert_allclose(ref[b], inputs["describe/slots"][ident == j].mean(0), atol=1e-4)
    assert state["matched_frames"].tolist() == [20, 20, 20]
    assert state["episode"].tolist() == [7]


def _check_bound(out, inputs, ident, ref_proto):
    n_frames = len(ident)
    for t in range(n_frames):
        present = set(ident[t][ident[t] >= 0].tolist())
        for b, j in enumerate(ref_proto):
            if j in present:  # the slot holding prototype j is bound to reference slot b
                s = out["bind/assignment"][t, b]
                assert ident[t, s] == j
                assert out["bind/present"][t, b]
                np.testing.assert_array_equal(out["bind/slots"][t, b], inputs["describe/slots"][t, s])
            else:  # missing objects are zero-filled and flagged
                assert not out["bind/present"][t, b]
                assert out["bind/assignment"][t, b] == -1
                assert np.all(out["bind/slots"][t, b] == 0)
    np.testing.assert_array_equal(out["bind/vector"], out["bind/slots"].reshape(n_frames, -1))


def _fitted(protos):
    state = fit(BindParams(), _frames(protos, 10, seed=2)[0])
    ref_proto = np.linalg.norm(state["reference"][:, None] - protos[None], axis=-1).argmin(1)
    assert sorted(ref_proto.tolist()) == list(range(len(protos)))
    return state, ref_proto


def test_permuted_slots_are_bound_in_reference_order():
    protos = _objects(3)
    state, ref_proto = _fitted(protos)
    inputs, ident = _frames(protos, 30, seed=3, drop=0.3)
    out = compute(BindParams(), inputs, state)
    for name, arr in out.items():
        spec(name).check(arr)
    assert out["bind/vector"].shape == (30, 3 * D)
    assert not out["bind/present"].all()  # some objects really were missing
    _check_bound(out, inputs, ident, ref_proto)


def test_distractors_are_discarded():
    protos = _objects(3)
    state, ref_proto = _fitted(protos)
    inputs, ident = _frames(protos, 20, seed=4, distractor=True)
    out = compute(BindParams(), inputs, state)
    assert out["bind/present"].all()
    _check_bound(out, inputs, ident, ref_proto)


def test_max_distance_keeps_a_distractor_out_of_a_missing_slot():
    protos = _objects(3)
    state, ref_proto = _fitted(protos)
    inputs, ident = _frames(protos, 30, seed=5, drop=0.3, distractor=True)
    # without a limit (the paper) the distractor fills some missing object's slot
    loose = compute(BindParams(), inputs, state)
    bound_ids = np.take_along_axis(ident, loose["bind/assignment"].astype(np.int64).clip(0), axis=1)
    assert np.any(loose["bind/present"] & (bound_ids == -2))
    _check_bound(compute(BindParams(max_distance=5.0), inputs, state), inputs, ident, ref_proto)


def test_empty_frame_binds_nothing():
    protos = _objects(2)
    state = fit(BindParams(), _frames(protos, 5, seed=4)[0])
    inputs = {
        "describe/slots": np.zeros((1, K, D), np.float32),
        "describe/valid": np.zeros((1, K), bool),
        "describe/colour": np.zeros((1, K, 3), np.float32),
        "cluster/labels": np.zeros((1, GRID, GRID), np.int8),
    }
    out = compute(BindParams(), inputs, state)
    assert not out["bind/present"].any()
    assert np.all(out["bind/vector"] == 0)
    k = len(state["reference"])
    np.testing.assert_array_equal(out["bind/vector_geom"].reshape(k, D + 8)[:, :D], state["reference"])


def test_explicit_k_star_and_errors():
    protos = _objects(3)
    inputs, _ = _frames(protos, 6, seed=5)
    assert fit(BindParams(k_star=2), inputs)["reference"].shape == (2, D)
    with pytest.raises(ValueError, match="episode 7 has at most 3"):
        fit(BindParams(k_star=4), inputs)
    empty = dict(inputs, **{"describe/valid": np.zeros_like(inputs["describe/valid"])})
    with pytest.raises(ValueError, match="episode 7 has no objects"):
        fit(BindParams(), empty)
    with pytest.raises(ValueError, match="fit"):
        compute(BindParams(), inputs, {})


def _with_counts(counts) -> dict[str, np.ndarray]:
    """Describe-like inputs of one episode whose frames hold `counts` segments (random slots)."""
    rng = np.random.default_rng(3)
    counts = rng.permutation(np.asarray(counts))
    n = counts.size
    valid = np.arange(8)[None, :] < counts[:, None]
    return {
        "describe/slots": rng.normal(size=(n, 8, D)).astype(np.float32),
        "describe/valid": valid,
        "describe/colour": rng.uniform(size=(n, 8, 3)).astype(np.float32),
        "describe/area": valid / 8.0,
        "cluster/labels": np.zeros((n, GRID, GRID), np.int8),
        "frames/episode_index": np.zeros(n, np.int64),
    }


def test_k_star_is_the_median_object_count_not_a_fragile_mode():
    # sim_pickupcup's reference demo: 14 frames of 4 segments, 13 of 5, 8 of 6, 3 of 7; the mode
    # (4) flips on one frame, the median (5) is what the demo mostly holds
    inputs = _with_counts(np.repeat([4, 5, 6, 7], [14, 13, 8, 3]))
    assert fit(BindParams(), inputs)["reference"].shape == (5, D)
    assert fit(BindParams(k_star_rule="mode"), inputs)["reference"].shape == (4, D)
    # an even split goes to the larger count; frames without objects do not count
    assert fit(BindParams(), _with_counts([0, 0, 0, 3, 3, 4, 4]))["reference"].shape == (4, D)


def test_select_fit_frames_returns_one_whole_episode():
    ctx = FitContext(
        episode_index=np.array([3, 4, 5]),
        episode_from=np.array([0, 10, 25]),
        episode_to=np.array([10, 25, 30]),
        n_frames=30,
    )
    np.testing.assert_array_equal(select_fit_frames(BindParams(episode=4), ctx), np.arange(10, 25))
    picks = [tuple(select_fit_frames(BindParams(seed=s), ctx)[[0, -1]]) for s in range(20)]
    assert set(picks) <= {(0, 9), (10, 24), (25, 29)} and len(set(picks)) > 1
    assert picks == [tuple(select_fit_frames(BindParams(seed=s), ctx)[[0, -1]]) for s in range(20)]
    with pytest.raises(ValueError, match=r"bind\.episode=9"):
        select_fit_frames(BindParams(episode=9), ctx)


def test_stage_declaration():
    assert STAGE.fit is fit and STAGE.select_fit_frames is select_fit_frames
    for name in STAGE.writes:
        assert spec(name).stage == "bind"


def test_geometry_vector_has_presence_patch_geometry_and_fills_missing_with_the_reference():
    protos = _objects(3)
    inputs, _ = _frames(protos, 20, seed=1)
    state = fit(BindParams(), inputs)
    test, ident = _frames(protos, 30, seed=4, drop=0.3)
    out = compute(BindParams(), test, state)
    k = state["reference"].shape[0]
    v = out["bind/vector_geom"].reshape(30, k, D + 8)
    present = out["bind/present"]
    assert (~present).any() and present.any()
    np.testing.assert_array_equal(v[..., D], present.astype(np.float32))
    # present: the frame's own slot and its patch-grid geometry (object j: row j, columns 0..j)
    for t, b in zip(*np.nonzero(present)):
        j = ident[t, out["bind/assignment"][t, b]]
        np.testing.assert_array_equal(v[t, b, :D], test["describe/slots"][t, out["bind/assignment"][t, b]])
        cy, cx, area = v[t, b, D + 1 : D + 4]
        assert cy == pytest.approx((j + 0.5) / GRID) and cx == pytest.approx((j + 1) / 2 / GRID)
        assert area == pytest.approx((j + 1) / GRID**2)
    # missing: the reference slot and the reference's mean geometry, not zeros
    t, b = np.argwhere(~present)[0]
    np.testing.assert_array_equal(v[t, b, :D], state["reference"][b])
    np.testing.assert_array_equal(v[t, b, D + 1 :], state["reference_geometry"][b])
    assert np.abs(v[t, b, :D]).sum() > 0
    # the paper's vector stays zero-filled
    assert np.all(out["bind/slots"][t, b] == 0)


def test_chroma_ignores_grey_shading():
    greys = np.array([[0.1, 0.1, 0.1], [0.5, 0.5, 0.5], [0.9, 0.9, 0.9]])
    np.testing.assert_allclose(chroma(greys), 0, atol=1e-12)
    np.testing.assert_allclose(chroma(np.array([1.0, 0.0, 0.0])), [1.0, 0.5])
    np.testing.assert_allclose(chroma(np.array([0.0, 0.0, 1.0])), [0.0, -1.0])


def test_colour_tells_apart_objects_whose_features_match():
    """Two cups the feature cannot tell apart (a red and a blue one), and a third object."""
    protos = _objects(3)
    protos[1] = protos[0] + 0.01  # same kind of object: the features differ less than their noise
    colours = np.array([[0.8, 0.1, 0.1], [0.1, 0.2, 0.9], [0.5, 0.5, 0.5]], np.float32)
    reference, _ = _frames(protos, 20, seed=1, colours=colours)
    test, ident = _frames(protos, 40, seed=6, colours=colours)

    def share_bound_right(params: BindParams) -> float:
        state = fit(params, reference)
        ref_proto = np.linalg.norm(
            state["reference_colour"][:, None] - chroma(colours)[None], axis=-1
        ).argmin(1)
        out = compute(params, test, state)
        held = np.take_along_axis(ident, out["bind/assignment"].astype(np.int64), axis=1)
        cups = ref_proto < 2
        return float((held[:, cups] == ref_proto[None, cups]).mean())

    assert share_bound_right(BindParams()) == 1.0
    assert share_bound_right(BindParams(colour_weight=0.0)) < 0.85  # the paper's matching swaps the cups


def test_geometry_only_vector_is_vector_geom_without_features():
    protos = _objects(3)
    state = fit(BindParams(), _frames(protos, 20, seed=1)[0])
    test, _ = _frames(protos, 12, seed=4, drop=0.3)
    out = compute(BindParams(), test, state)
    k = state["reference"].shape[0]
    full = out["bind/vector_geom"].reshape(12, k, D + 8)
    np.testing.assert_array_equal(out["bind/geometry"].reshape(12, k, 8), full[..., D:])
