import math

import numpy as np
import pytest

from pipeline.eval.metrics import (
    ari,
    covering,
    fragmentation,
    frame_scores,
    mean_scores,
    msc,
    object_ious,
    temporal_consistency,
    upsample_labels,
    video_fg_ari,
)


def _random_map(seed: int = 0, k: int = 4) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, k, size=(12, 9))


def test_identical_partitions_score_one():
    gt = _random_map()
    for name, value in frame_scores(gt, gt.copy()).items():
        assert value == pytest.approx(1.0), name


def test_permuted_labels_score_one():
    gt = _random_map()
    perm = np.array([7, 3, 9, 1])
    scores = frame_scores(gt, perm[gt])
    for name, value in scores.items():
        assert value == pytest.approx(1.0), name


def test_known_split_case_by_hand():
    gt = np.array([[1, 1, 1, 2, 2, 2]])
    pred = np.array([[1, 1, 2, 2, 3, 3]])
    # pairs together in both: 2; gt pairs 6, pred pairs 3, all pairs 15
    # ARI = (2 - 6*3/15) / ((6+3)/2 - 6*3/15) = 0.8 / 3.3
    assert ari(gt, pred) == pytest.approx(8 / 33)
    # best IoUs: gt1 ~ pred1 2/3, gt2 ~ pred3 2/3
    assert msc(gt, pred) == pytest.approx(2 / 3)


def test_weighted_and_unweighted_covering_differ_by_hand():
    gt = np.array([[1, 1, 1, 1, 2, 2]])
    pred = np.array([[1, 1, 1, 2, 2, 2]])
    # gt1 (4 px) best IoU 3/4 with pred1; gt2 (2 px) best 2/3 with pred2
    assert covering(gt, pred) == pytest.approx((3 / 4 + 2 / 3) / 2)
    assert covering(gt, pred, weighted=True) == pytest.approx((4 * 3 / 4 + 2 * 2 / 3) / 6)


def test_foreground_variants_ignore_gt_background_by_hand():
    gt = np.array([[0, 0, 1, 1, 2, 2]])
    pred = np.array([[5, 5, 5, 5, 7, 7]])  # background merged with object 1
    # full ARI: together-in-both pairs 3, gt pairs 3, pred pairs 7, all 15 -> (3-1.4)/(5-1.4)
    assert ari(gt, pred) == pytest.approx(4 / 9)
    assert ari(gt, pred, foreground=True) == pytest.approx(1.0)
    assert msc(gt, pred) == pytest.approx((0.5 + 0.5 + 1.0) / 3)
    # Genesis FG-MSC: object 1 (2 px) against the whole predicted segment 5 (4 px): IoU 1/2
    assert msc(gt, pred, foreground=True) == pytest.approx((0.5 + 1.0) / 2)


def test_genesis_fg_msc_by_hand():
    """Genesis' average_segcover(ignore_background=True): objects only, whole predicted segments."""
    gt = np.array([[0, 0, 0, 1, 1, 1, 2, 2]])
    pred = np.array([[3, 3, 4, 4, 4, 4, 4, 5]])
    # object 1 (px 3-5) vs segment 4 (px 2-6): 3/5; object 2 (px 6-7): vs 4 -> 1/6, vs 5 -> 1/2
    assert covering(gt, pred, foreground=True) == pytest.approx((3 / 5 + 1 / 2) / 2)
    # weighted by object size (3 and 2 px)
    assert covering(gt, pred, foreground=True, weighted=True) == pytest.approx((3 * 3 / 5 + 2 * 1 / 2) / 5)
    # background is covered too in plain MSC: bg (px 0-2) vs segment 3: 2/3
    assert covering(gt, pred) == pytest.approx((2 / 3 + 3 / 5 + 1 / 2) / 3)
    # a prediction that only covers objects perfectly but merges them with background scores < 1
    assert covering(gt, np.array([[1, 1, 1, 1, 1, 1, 2, 2]]), foreground=True) == pytest.approx(
        (1 / 2 + 1) / 2
    )


def test_no_foreground_is_nan_and_skipped_in_means():
    gt = np.zeros((4, 4), np.int64)
    assert math.isnan(ari(gt, gt, foreground=True))
    assert math.isnan(msc(gt, gt, foreground=True))
    gts = np.stack([gt, np.eye(4, dtype=np.int64)])
    means = mean_scores(gts, gts.copy())
    assert means["fg_ari"] == pytest.approx(1.0) and means["ari"] == pytest.approx(1.0)


def test_upsample_nearest_blocks_and_uneven_grid():
    labels = np.array([[1, 2], [3, 4]])
    up = upsample_labels(labels, (4, 6))
    np.testing.assert_array_equal(up[:2, :3], 1)
    np.testing.assert_array_equal(up[2:, 3:], 4)
    uneven = upsample_labels(np.arange(9).reshape(3, 3), (7, 5))
    assert uneven.shape == (7, 5) and set(np.unique(uneven)) == set(range(9))
    batch = upsample_labels(np.stack([labels, labels + 4]), (4, 4))
    assert batch.shape == (2, 4, 4) and batch[1, 3, 3] == 8


def test_patch_predictions_are_upsampled_and_shapes_checked():
    gt = upsample_labels(np.array([[0, 1], [2, 0]]), (8, 8))
    assert frame_scores(gt, np.array([[4, 5], [6, 4]]))["msc"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="differ in shape"):
        ari(gt, gt[:4])


def test_object_ious_are_the_fg_msc_terms_by_hand():
    gt = np.array([[0, 0, 0, 1, 1, 1, 2, 2]])
    pred = np.array([[3, 3, 4, 4, 4, 4, 4, 5]])
    ious = object_ious(gt, pred)
    assert ious == pytest.approx({1: 3 / 5, 2: 1 / 2})
    assert np.mean(list(ious.values())) == pytest.approx(covering(gt, pred, foreground=True))


def test_fragmentation_by_hand():
    gt = np.array([[0, 1, 1, 1, 2, 2, 0, 0]])
    # object 1 owns predicted 1 and 2 (3 is mostly background); object 2 owns predicted 4
    pred = np.array([[0, 1, 1, 2, 4, 4, 3, 3]])
    assert fragmentation(gt, pred) == pytest.approx((2 + 1) / 2)
    # one segment per object: 1; a segment spilling over both goes to the larger, the other owns none
    assert fragmentation(gt, np.array([[0, 5, 5, 5, 7, 7, 0, 0]])) == 1.0
    assert fragmentation(gt, np.array([[0, 5, 5, 5, 5, 5, 0, 0]])) == 1.0
    assert math.isnan(fragmentation(gt, np.zeros_like(gt)))  # predicted background only


def test_temporal_consistency_by_hand():
    gt = np.array([[[1, 1, 2, 2]], [[1, 1, 2, 2]], [[1, 1, 0, 0]]])
    # frame 0 -> 1: object 1 keeps id 3, object 2 swaps from 4 to 3; frame 1 -> 2: object 1 keeps 3
    pred = np.array([[[3, 3, 4, 4]], [[3, 3, 3, 3]], [[3, 3, 0, 0]]])
    assert temporal_consistency(gt, pred) == (2, 3)
    # an object lost to background (dominant label 0) does not keep its id
    lost = np.array([[[3, 3, 4, 4]], [[0, 0, 4, 4]], [[0, 0, 0, 0]]])
    assert temporal_consistency(gt, lost) == (1, 3)


def test_video_fg_ari_needs_ids_that_hold_across_frames():
    gt = np.array([[[0, 1, 1, 2, 2]], [[0, 1, 1, 2, 2]]])
    same = np.array([[[0, 5, 5, 6, 6]], [[9, 5, 5, 6, 6]]])
    swapped = np.array([[[0, 5, 5, 6, 6]], [[0, 6, 6, 5, 5]]])
    assert video_fg_ari(gt, same) == pytest.approx(1.0)
    # per frame both are perfect; over the episode the swap mixes the objects: ARI of
    # gt [1,1,2,2,1,1,2,2] vs pred [5,5,6,6,6,6,5,5]: every cell holds 2, so pairs together in
    # both: 4 x C(2,2) = 4; gt pairs 2 x C(4,2) = 12, pred pairs 12, all pairs C(8,2) = 28;
    # ARI = (4 - 12*12/28) / (12 - 12*12/28) = -1/6
    assert all(ari(g, s, foreground=True) == pytest.approx(1.0) for g, s in zip(gt, swapped))
    assert video_fg_ari(gt, swapped) == pytest.approx(-1 / 6)
