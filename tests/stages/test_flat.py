import numpy as np
import pytest

from schemas.specs import spec
from stages.flat import STAGES, FlatClsParams, FlatPoolParams, compute_cls, compute_pool


def test_flat_cls_copies_the_token():
    cls = np.random.default_rng(0).normal(size=(3, 10)).astype(np.float32)
    out = compute_cls(FlatClsParams(), {"attend/cls_token": cls}, {})
    spec("flat_cls/vector").check(out["flat_cls/vector"])
    np.testing.assert_array_equal(out["flat_cls/vector"], cls)


def test_flat_pool_is_the_float32_mean_of_keys():
    # float16 values whose float16 running sum would lose precision
    keys = np.full((2, 400, 4), 1000.0, np.float16)
    keys[1, :, 0] = np.arange(400) % 7
    out = compute_pool(FlatPoolParams(), {"attend/keys": keys}, {})
    vec = out["flat_pool/vector"]
    spec("flat_pool/vector").check(vec)
    np.testing.assert_allclose(vec[0], 1000.0)
    np.testing.assert_allclose(vec[1, 0], (np.arange(400) % 7).mean(), rtol=1e-6)
    with pytest.raises(ValueError, match="no patches"):
        compute_pool(FlatPoolParams(), {"attend/keys": np.zeros((1, 0, 4), np.float16)}, {})


def test_declarations():
    names = {s.name: s for s in STAGES}
    assert set(names) == {"flat_cls", "flat_pool"}
    for s in STAGES:
        for w in s.writes:
            assert spec(w).stage == s.name
