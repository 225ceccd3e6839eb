import numpy as np
import pytest

from schemas.specs import spec
from stages.describe import STAGE, DescribeParams, compute


def _inputs(labels: np.ndarray, d: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    f, gh, gw = labels.shape
    rng = np.random.default_rng(seed)
    feats = rng.normal(size=(f, gh * gw, d)).astype(np.float16)
    grid = np.tile(np.array([gh, gw], np.int16), (f, 1))
    image = rng.integers(0, 256, size=(f, gh * 4, gw * 4, 3), dtype=np.uint8)
    return {
        "attend/feats": feats,
        "attend/grid_shape": grid,
        "cluster/labels": labels.astype(np.int8),
        "frames/image": image,
    }


def test_mean_feature_and_patch_geometry():
    labels = np.zeros((1, 4, 4), np.int8)
    labels[0, 0:2, 0:2] = 1  # top-left 2x2
    labels[0, 3, 1:4] = 3  # bottom row, 3 patches
    inp = _inputs(labels)
    out = compute(DescribeParams(max_slots=4), inp, {})
    for name, arr in out.items():
        spec(name).check(arr)
    assert out["describe/valid"][0].tolist() == [True, True, False, False]
    x = inp["attend/feats"][0].astype(np.float32)
    flat = labels[0].reshape(-1)
    np.testing.assert_allclose(out["describe/slots"][0, 0], x[flat == 1].mean(0), rtol=1e-6)
    np.testing.assert_allclose(out["describe/slots"][0, 1], x[flat == 3].mean(0), rtol=1e-6)
    assert np.all(out["describe/slots"][0, 2:] == 0)
    # cell centres: object 1 covers rows/cols 0..1 -> centre 1/4; object 3 row 3 -> 3.5/4, cols 1..3 -> 2.5/4
    np.testing.assert_allclose(out["describe/centroid"][0, 0], [0.25, 0.25])
    np.testing.assert_allclose(out["describe/centroid"][0, 1], [3.5 / 4, 2.5 / 4])
    np.testing.assert_allclose(out["describe/area"][0, :2], [4 / 16, 3 / 16])
    np.testing.assert_allclose(out["describe/bbox"][0, 0], [0, 0, 0.5, 0.5])
    np.testing.assert_allclose(out["describe/bbox"][0, 1], [0.75, 0.25, 1.0, 1.0])


def test_pixel_masks_give_the_geometry_when_present():
    labels = np.zeros((1, 2, 2), np.int8)
    labels[0, 0, 0] = 1
    labels[0, 1, 1] = 2
    masks = np.zeros((1, 8, 8), np.uint8)
    masks[0, 0:3, 0:5] = 1  # CRF grew object 1; object 2 vanished from the pixel mask
    inp = _inputs(labels) | {"refine/masks": masks}
    out = compute(DescribeParams(max_slots=2), inp, {})
    np.testing.assert_allclose(out["describe/area"][0, 0], 15 / 64)
    np.testing.assert_allclose(out["describe/centroid"][0, 0], [1.5 / 8, 2.5 / 8])
    np.testing.assert_allclose(out["describe/bbox"][0, 0], [0, 0, 3 / 8, 5 / 8])
    # object 2 falls back to its patch geometry
    np.testing.assert_allclose(out["describe/area"][0, 1], 1 / 4)
    np.testing.assert_allclose(out["describe/bbox"][0, 1], [0.5, 0.5, 1, 1])


def test_more_objects_than_slots_keeps_the_largest():
    labels = np.zeros((1, 4, 4), np.int8)
    labels[0, 0, :] = 1  # 4 patches
    labels[0, 1, 0] = 2  # 1 patch
    labels[0, 2:, :] = 3  # 8 patches
    out = compute(DescribeParams(max_slots=2), _inputs(labels), {})
    assert out["describe/valid"][0].all()
    np.testing.assert_allclose(out["describe/area"][0], [4 / 16, 8 / 16])


def test_all_background_frame_gives_empty_slots():
    labels = np.zeros((2, 3, 3), np.int8)
    labels[1, 1, 1] = 1
    out = compute(DescribeParams(), _inputs(labels), {})
    assert out["describe/slots"].shape == (2, 8, 6)
    assert not out["describe/valid"][0].any()
    assert np.all(out["describe/slots"][0] == 0)
    assert out["describe/valid"][1].sum() == 1


def test_grid_mismatch_names_the_frame():
    labels = np.zeros((2, 3, 3), np.int8)
    inp = _inputs(labels)
    inp["attend/grid_shape"][1] = (3, 4)
    with pytest.raises(ValueError, match="chunk frame 1"):
        compute(DescribeParams(), inp, {})


def test_stage_declaration():
    assert STAGE.name == "describe"
    assert "refine/masks" in STAGE.optional_reads
    for name in STAGE.writes:
        assert spec(name).stage == "describe"
    with pytest.raises(ValueError):
        DescribeParams(max_slots=0)


def test_colour_is_the_mean_rgb_under_the_patches():
    labels = np.zeros((1, 2, 2), np.int8)
    labels[0, 0, 0] = 1
    labels[0, 1, :] = 2
    inp = _inputs(labels)
    image = np.zeros((1, 6, 6, 3), np.uint8)  # not a multiple of 4 px per patch: 3 px each
    image[0, :3, :3] = (255, 0, 0)  # patch (0, 0) red
    image[0, 3:, :3] = (0, 0, 255)  # patch (1, 0) blue, patch (1, 1) black
    inp["frames/image"] = image
    out = compute(DescribeParams(max_slots=3), inp, {})
    np.testing.assert_allclose(out["describe/colour"][0, 0], [1, 0, 0])
    np.testing.assert_allclose(out["describe/colour"][0, 1], [0, 0, 0.5])
    assert np.all(out["describe/colour"][0, 2] == 0)
    with pytest.raises(ValueError, match="frames/image"):
        compute(DescribeParams(), inp | {"frames/image": image[:, :, :, 0]}, {})
