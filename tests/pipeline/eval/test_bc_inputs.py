"""soft_compact's projection: fitted on training rows only, shared by the slots, geometry kept."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.eval.bc_inputs import GEOMETRY_DIMS, ProjectedPolicy, SlotProjection


def rows(n: int, slots: int = 3, dim: int = 6, seed: int = 0) -> np.ndarray:
    """Slot features on a 2-D plane of a 6-D space (axes e0 and e1), geometry 8 numbers per slot,
    slot 2 missing (present 0, features 0) in every other row."""
    rng = np.random.default_rng(seed)
    feats = np.zeros((n, slots, dim))
    feats[..., 0] = rng.normal(0, 3, (n, slots))
    feats[..., 1] = rng.normal(0, 1, (n, slots))
    geom = rng.uniform(0, 1, (n, slots, GEOMETRY_DIMS))
    geom[..., 0] = 1.0
    geom[::2, 2, 0] = 0.0
    feats[::2, 2] = 0.0
    return np.concatenate([feats, geom], 2).reshape(n, -1)


def test_the_projection_finds_the_plane_and_keeps_the_geometry():
    train = rows(200)
    p = SlotProjection.fit(train, slots=3, components=2)
    # the principal axes span e0, e1: the projection loses nothing of the features
    span = p.axes[:2, :2]
    assert abs(np.linalg.det(span)) == pytest.approx(1.0, abs=1e-6)
    assert np.abs(p.axes[2:]).max() < 1e-9
    out = p.transform(train).reshape(200, 3, 2 + GEOMETRY_DIMS)
    np.testing.assert_allclose(out[..., 2:], train.reshape(200, 3, -1)[..., 6:], rtol=1e-6)
    assert p.out_dim == 3 * (2 + GEOMETRY_DIMS)
    # the largest variance (std 3 along e0) comes first
    assert out[..., 0].std() == pytest.approx(3.0, rel=0.15)


def test_missing_slots_do_not_pull_the_mean():
    p = SlotProjection.fit(rows(200), slots=3, components=2)
    assert np.abs(p.mean[:2]).max() < 0.5  # the zeros of missing slots would bias it by ~1/6 of nothing
    np.testing.assert_allclose(p.mean[2:], 0.0, atol=1e-12)


def test_fewer_samples_than_components_leave_the_rest_zero():
    p = SlotProjection.fit(rows(1), slots=3, components=4)  # 2 present slots: 2 samples, 2 axes
    assert np.abs(p.axes[:, 2:]).max() == 0.0


class Linear:
    def act(self, x):
        return x.sum(axis=1, keepdims=True)


def test_projected_policy_projects_the_features_and_passes_the_state():
    train = rows(50)
    p = SlotProjection.fit(train, slots=3, components=2)
    state = np.arange(50 * 4, dtype=np.float32).reshape(50, 4)
    policy = ProjectedPolicy(p, Linear(), raw_dim=train.shape[1])
    got = policy.act(np.concatenate([train, state], 1))
    want = np.concatenate([p.transform(train), state], 1).sum(1, keepdims=True)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert policy.act(np.concatenate([train[0], state[0]])).shape == (1,)
