from __future__ import annotations

import numpy as np
import pytest

from stages.ingest import STAGE, IngestParams, transform


def _inputs(n=3, h=40, w=60, masks=True):
    rng = np.random.default_rng(0)
    out = {
        "source/image": rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
        "source/episode_index": np.full(n, 4),
        "source/frame_index": np.arange(n),
        "source/timestamp": np.arange(n) / 10.0,
        "source/action": rng.normal(size=(n, 2)).astype(np.float32),
        "source/state": rng.normal(size=(n, 5)).astype(np.float32),
    }
    if masks:
        m = np.zeros((n, h, w), np.uint8)
        m[:, :, w // 2 :] = 3  # right half is object 3
        out["source/gt_masks"] = m
    return out


@pytest.mark.parametrize("policy", ["resize", "center_crop", "pad"])
def test_policies_give_square_frames_and_matching_masks(policy):
    out = STAGE.compute(IngestParams(size=32, policy=policy), _inputs(), {})
    assert out["frames/image"].shape == (3, 32, 32, 3) and out["frames/image"].dtype == np.uint8
    m = out["ground_truth/masks"]
    assert m.shape == (3, 32, 32)
    assert set(np.unique(m)) <= {0, 3}  # nearest-neighbour: no invented ids
    # the object stays in the right half under every policy
    cols = np.nonzero((m[0] == 3).any(axis=0))[0]
    assert cols.min() >= 15 and cols.max() <= 31


def test_center_crop_keeps_the_centre():
    img = np.zeros((1, 40, 80, 3), np.uint8)
    img[:, :, 20:60] = 255  # the central square
    out = transform(img, 40, "center_crop", 0)
    assert out.min() == 255


def test_pad_keeps_everything_and_pads_black():
    img = np.full((1, 20, 40, 3), 200, np.uint8)
    out = transform(img, 40, "pad", 0)
    assert out[0, :10].max() == 0 and out[0, 10:30].min() == 200


def test_size_none_keeps_source_resolution():
    out = STAGE.compute(IngestParams(size=None), _inputs(masks=False), {})
    assert out["frames/image"].shape == (3, 40, 60, 3)
    assert "ground_truth/masks" not in out


def test_nan_action_names_episode_and_frame():
    x = _inputs()
    x["source/action"][2, 1] = np.nan
    with pytest.raises(ValueError, match="action is not finite at episode 4 frame 2"):
        STAGE.compute(IngestParams(), x, {})


def test_too_small_size_rejected():
    with pytest.raises(ValueError, match="at least 8"):
        IngestParams(size=4)
