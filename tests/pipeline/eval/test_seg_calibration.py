"""Calibration rows of eval-seg: ground truth on the patch grid, oracle k, oracle foreground."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.eval.seg_calibration import (
    at_maskcut_scale,
    crf_masks,
    maskcut_labels,
    maskcut_own_crf,
    odin_labels,
    patch_truth,
    soft_labels,
)
from stages import cluster, maskcut, odin, refine


def _gt() -> np.ndarray:
    """One 8x8-pixel frame on a 2x2 patch grid (4x4 px patches)."""
    gt = np.zeros((1, 8, 8), np.uint8)
    gt[0, :4, :4] = 1  # object 1 fills patch (0, 0)
    gt[0, :4, 4:7] = 2  # object 2 covers 12/16 of patch (0, 1)
    gt[0, 4, 4] = 3  # object 3: one pixel, less than half a patch
    return gt


def test_patch_truth_by_hand():
    t = patch_truth(_gt(), (2, 2))
    np.testing.assert_allclose(t.fg_fraction[0], [[1.0, 0.75], [0.0, 1 / 16]])
    np.testing.assert_array_equal(t.ids[0], [[1, 2], [0, 0]])
    assert t.n_objects[0] == 2  # object 3 covers 1 px < half a patch (8 px): not countable


def _blocks(gt_patch: np.ndarray, seed: int = 0) -> np.ndarray:
    """Rollout-like matrix, strong within each id."""
    g = gt_patch.ravel()
    rng = np.random.default_rng(seed)
    r = (g[:, None] == g[None, :]) * rng.uniform(0.5, 1.0, (g.size, g.size)) + 0.05 * rng.random(
        (g.size,) * 2
    )
    return (r / r.sum(1, keepdims=True) + np.eye(g.size)).astype(np.float32)


def test_oracle_k_forces_the_cluster_count():
    gh = gw = 8
    ids = np.zeros((gh, gw), np.int64)
    ids[1:4, 1:4], ids[5:7, 1:7], ids[1:4, 5:7] = 1, 2, 3
    rollout = _blocks(ids)[None]
    keep = (ids > 0).reshape(1, -1)
    p = cluster.Params(min_area=0.0)
    for k in (2, 3, 4):
        labels = soft_labels(rollout, keep, (gh, gw), p, np.array([k]))
        assert labels.max() == k
    free = soft_labels(rollout, keep, (gh, gw), p, None)
    assert (free[0][ids == 0] == 0).all()


def test_baseline_oracle_k():
    rng = np.random.default_rng(0)
    protos = rng.normal(size=(4, 16))
    ids = np.repeat(np.arange(4), 16)
    keys = (protos[ids] + 0.05 * rng.normal(size=(64, 16)))[None].astype(np.float32)
    lab = odin_labels(keys, (8, 8), odin.OdinParams(), np.array([3]))
    assert lab.max() == 4  # objects + 1: ODIN's background is a segment too
    cuts = maskcut_labels(keys, (8, 8), maskcut.MaskCutParams(), np.array([2]))
    assert 1 <= cuts.max() <= 2


def test_maskcut_scale_narrows_the_crf_widths_on_small_frames_only():
    p = refine.Params()
    small = at_maskcut_scale(p, 224, 160)
    assert small.gauss_sxy == pytest.approx(p.gauss_sxy * 224 / 480)
    assert small.bilat_sxy == pytest.approx(p.bilat_sxy * 224 / 480)
    assert (small.bilat_srgb, small.confidence, small.n_iter) == (p.bilat_srgb, p.confidence, p.n_iter)
    assert at_maskcut_scale(p, 480, 480) == p


def test_maskcut_own_crf_is_its_scale_with_its_colour_std():
    p = refine.Params()
    own = maskcut_own_crf(p, 224, 224)
    assert (own.gauss_sxy, own.bilat_sxy) == pytest.approx((p.gauss_sxy * 224 / 480, p.bilat_sxy * 224 / 480))
    assert own.bilat_srgb == 5 != p.bilat_srgb  # CutLER crf.py's Bi_RGB_STD; refine's was tuned for SOFT
    assert (own.confidence, own.n_iter, own.gauss_compat, own.bilat_compat) == (
        p.confidence,
        p.n_iter,
        p.gauss_compat,
        p.bilat_compat,
    )


def test_a_faint_small_object_survives_the_crf_at_maskcut_scale_only():
    """Why the ceiling has two CRF rows: refine's widths on a 224-px frame (2x MaskCut's) give a
    faint three-patch object to the background that covers the rest of the frame."""
    p = refine.Params()
    for contrast, kept_by_refine in ((11, False), (25, True)):
        image = np.full((1, 224, 224, 3), 120, np.uint8)
        image[0, 98:112, 98:140] = 120 + contrast  # one patch high, three wide (14 px patches)
        labels = np.zeros((1, 16, 16), np.int64)
        labels[0, 7, 7:10] = 1
        assert (crf_masks(image, labels, p) == 1).any() == kept_by_refine, contrast
        assert (crf_masks(image, labels, at_maskcut_scale(p, 224, 224)) == 1).sum() >= 14 * 42 * 0.9
