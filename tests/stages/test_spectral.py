import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from stages.spectral import eigengap_k, minmax, spectral_clusters, spectral_embedding


def _blocks(sizes: list[int], inside: float, outside: float, noise: float, seed: int) -> tuple:
    rng = np.random.default_rng(seed)
    truth = np.repeat(np.arange(len(sizes)), sizes)
    w = np.where(truth[:, None] == truth[None, :], inside, outside) + noise * rng.random((truth.size,) * 2)
    w = 0.5 * (w + w.T)
    perm = rng.permutation(truth.size)  # block order must not matter
    return w[np.ix_(perm, perm)], truth[perm]


@pytest.mark.parametrize("sizes", [[30, 30], [40, 25, 15], [50, 30, 20, 12, 8]])
def test_eigengap_finds_block_count_and_clusters_exactly(sizes):
    w, truth = _blocks(sizes, inside=0.9, outside=0.05, noise=0.05, seed=len(sizes))
    labels, k = spectral_clusters(w, k_min=1, k_max=8, seed=0)
    assert k == len(sizes)
    assert adjusted_rand_score(truth, labels) == 1.0


def test_embedding_spectrum_of_disconnected_blocks():
    w, _ = _blocks([20, 20, 20], inside=1.0, outside=0.0, noise=0.0, seed=0)
    vals, vecs = spectral_embedding(w, k_max=5)
    assert vals.shape == (6,) and vecs.shape == (60, 6)
    assert np.all(np.diff(vals) >= -1e-9)
    np.testing.assert_allclose(vals[:3], 0.0, atol=1e-6)  # one zero eigenvalue per component
    assert vals[3] > 0.5


def test_embedding_matches_full_decomposition():
    rng = np.random.default_rng(1)
    a = rng.random((50, 50))
    a = a + a.T
    vals, _ = spectral_embedding(a, k_max=4)
    d = 1 / np.sqrt(a.sum(1))
    lap = np.eye(50) - a * d[:, None] * d[None, :]
    np.testing.assert_allclose(vals, np.linalg.eigvalsh(lap)[:5], atol=1e-5)


def test_eigengap_bounds_and_ties():
    ev = np.array([0.0, 0.01, 0.05, 0.9, 0.95])
    assert eigengap_k(ev, 1, 4) == 3
    assert eigengap_k(ev, 1, 2) == 2  # the best gap in range, not overall
    assert eigengap_k(np.array([0.0, 0.1, 0.2, 0.3]), 1, 3) == 1  # ties go to the smaller k
    assert eigengap_k(ev, 4, 8) == 4  # capped by the spectrum
    assert eigengap_k(np.array([0.0]), 1, 8) == 1
    with pytest.raises(ValueError, match="k_min"):
        eigengap_k(ev, 3, 2)


def test_nan_affinity_rejected():
    w = np.ones((4, 4))
    w[1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        spectral_embedding(w, 2)


def test_deterministic_given_seed():
    w, _ = _blocks([15, 15, 15], inside=0.5, outside=0.3, noise=0.4, seed=3)
    a, _ = spectral_clusters(w, 1, 6, seed=7)
    b, _ = spectral_clusters(w, 1, 6, seed=7)
    np.testing.assert_array_equal(a, b)


def test_minmax_over_mask():
    a = np.array([[5.0, 1.0], [3.0, 5.0]])
    off = ~np.eye(2, dtype=bool)
    np.testing.assert_allclose(minmax(a, off)[off], [0.0, 1.0])
    assert not minmax(np.full((3, 3), 2.0)).any()
