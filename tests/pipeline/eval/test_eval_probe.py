"""eval-probe: held-out linear read-outs of actions and object centroids, on real stores."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.eval.probe import STATE_ONLY, held_out_error, held_out_r2, object_centroids, probe_store

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def test_object_centroids_by_hand():
    masks = np.zeros((2, 10, 10), np.uint8)
    masks[0, 2:7, 4:9] = 3  # 25 px, centre (4, 6)
    masks[1, 0:1, 0:5] = 3  # 5 px < MIN_PIXELS: absent
    c = object_centroids(masks)
    assert set(c) == {3}
    np.testing.assert_allclose(c[3][0], [4.0, 6.0])
    assert np.isnan(c[3][1]).all()


def test_held_out_scores_separate_signal_from_noise():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(6), 40)
    from pipeline.eval.probe import _folds

    folds = _folds(groups, 3)
    x = rng.normal(size=(240, 8))
    y = x @ rng.normal(size=(8, 2)) + 0.01 * rng.normal(size=(240, 2))
    assert held_out_r2(x, y, folds) > 0.99
    assert held_out_r2(rng.normal(size=(240, 8)), y, folds) < 0.1
    err, base = held_out_error(x, y, folds)
    assert err < 0.1 * base
    # a constant target dimension is skipped, not divided by zero
    assert math.isfinite(held_out_r2(x, np.concatenate([y, np.ones((240, 1))], 1), folds))


def test_probe_store_rows(tiny_store):
    n_eps, k, rows = probe_store(tiny_store, ("flat_cls", "flat_pool"))
    assert n_eps >= 2 and k == min(5, n_eps)
    assert [r.feature_set for r in rows] == [STATE_ONLY, "flat_cls", "flat_pool"]
    for r in rows:
        assert r.dims > 0 and math.isfinite(r.action_r2) and r.action_r2 <= 1
        assert math.isfinite(r.action_state_r2)


def test_unknown_feature_set_is_a_clear_error(tiny_store):
    from pipeline.consumers.loader import LoaderError

    with pytest.raises(LoaderError, match="no_such_set"):
        probe_store(tiny_store, ("no_such_set",))


def test_binding_consistency_by_hand():
    from pipeline.eval.probe import binding_consistency

    # 4 frames, 2x2 patch grid, 20x20 pixels. Object 1 fills the top row, object 2 the bottom-left patch.
    masks = np.zeros((5, 20, 20), np.uint8)
    masks[:, :10, :] = 1
    masks[:4, 10:, :10] = 2  # object 2 is not in frame 4, which does not count for it
    labels = np.zeros((5, 2, 2), np.int8)
    labels[:, 0, :] = 1  # cluster 1 = the top row (object 1)
    labels[:, 1, 0] = 2  # cluster 2 = bottom-left (object 2)
    # describe slot 0 = cluster 1, slot 1 = cluster 2; bound slot b holds describe slot assignment[t, b]
    assignment = np.array([[0, 1], [0, 1], [1, 0], [0, -1], [-1, 1]], np.int16)
    out = binding_consistency(labels, assignment, 8, masks, [1, 2])
    assert out[1] == (0, 0.6, 0.2)  # object 1: bound slot 0 in 3 of 5 frames, slot 1 once, in no slot once
    assert out[2] == (1, 0.5, 0.25)  # object 2: slot 1 twice, slot 0 once, no slot once


def test_the_report_says_when_every_bound_slot_is_always_filled(tmp_path):
    from pipeline.eval.probe import ProbeReport

    def report(presence):
        return ProbeReport("d", tmp_path, 2, 2, [], {}, 1.0, presence=presence).table()

    always = report((0.993, 0.999, 0.985, 0.987))  # sim_pickupcup with k* by the mode
    assert "k* = 4, each filled in 98-100% of frames" in always and "say nothing" in always
    informative = report((0.972, 0.985, 0.919, 0.828, 0.966))  # with the median
    assert "k* = 5, each filled in 83-98% of frames" in informative and "say nothing" not in informative
    assert "bound slots" not in report(())
