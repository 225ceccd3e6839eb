import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from stages.cluster import Params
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
    labels, k, _ = spectral_clusters(w, k_min=1, k_max=8, seed=0)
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
    a, _, _ = spectral_clusters(w, 1, 6, seed=7)
    b, _, _ = spectral_clusters(w, 1, 6, seed=7)
    np.testing.assert_array_equal(a, b)


def test_minmax_over_mask():
    a = np.array([[5.0, 1.0], [3.0, 5.0]])
    off = ~np.eye(2, dtype=bool)
    np.testing.assert_allclose(minmax(a, off)[off], [0.0, 1.0])
    assert not minmax(np.full((3, 3), 2.0)).any()


def _noisy_blocks(k: int, seed: int, size: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """A dense affinity of k blocks of unequal size (20-40 nodes): within 0.6-1.0, between 0.2-0.5."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(size * 2 // 3, size * 4 // 3, k)  # each block >= knn_fraction of the nodes
    truth = np.repeat(np.arange(k), sizes)
    same = truth[:, None] == truth[None, :]
    w = np.where(same, rng.uniform(0.6, 1.0, same.shape), rng.uniform(0.2, 0.5, same.shape))
    w = (w + w.T) / 2
    np.fill_diagonal(w, 0.0)
    return w, truth


@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
def test_choose_k_recovers_k_on_noisy_dense_blocks(k):
    from sklearn.metrics import adjusted_rand_score

    from stages.spectral import choose_k

    for seed in range(3):
        w, truth = _noisy_blocks(k, seed)
        found, vals, _ = choose_k(w, 2, 8, knn_fraction=Params().knn_fraction)
        assert found == k, (seed, vals)
        labels, k2, _ = spectral_clusters(w, 2, 8, seed=0, knn_fraction=Params().knn_fraction)
        assert k2 == k and adjusted_rand_score(truth, labels) == 1.0


def test_dense_graph_eigengap_collapses_where_the_knn_graph_does_not():
    """Why cluster sparsifies: on a dense graph with strong between-block links, the first gap wins."""
    from stages.spectral import choose_k

    w, _ = _noisy_blocks(4, 0)
    assert choose_k(w, 1, 8, knn_fraction=0.0)[0] == 1
    assert choose_k(w, 1, 8, knn_fraction=Params().knn_fraction)[0] == 4


def test_knn_sparsify_keeps_strongest_edges_symmetrically():
    from stages.spectral import knn_count, knn_sparsify

    rng = np.random.default_rng(0)
    w = rng.random((20, 20))
    w = (w + w.T) / 2
    s = knn_sparsify(w, 3)
    np.testing.assert_array_equal(s, s.T)
    assert (np.diag(s) == 0).all()
    for i in range(20):
        off = np.delete(w[i], i)
        strongest = np.sort(off)[-3:]
        assert np.isin(strongest, s[i]).all()  # each node keeps its own 3 strongest
    assert knn_count(100, 0.2) == 20 and knn_count(10, 0.2) == 5 and knn_count(100, 0.0) == 0
    np.testing.assert_array_equal(knn_sparsify(w, 0), w)


@pytest.mark.parametrize("knn_fraction", [0.0, 0.2])
def test_batched_torch_spectra_equal_the_numpy_ones(knn_fraction):
    """spectra_torch on a batch of frames with different valid sets gives each frame the graph and
    spectrum `knn_sparsify` + `spectral_embedding` give it alone (eigenvectors up to sign)."""
    import torch

    from stages.spectral import knn_count, knn_sparsify, spectra_torch

    n, k_max = 90, 8
    frames, valid = [], []
    for seed, sizes in enumerate([[30, 30, 30], [40, 25], [20, 15, 10, 5], [6]]):
        w, _ = _blocks(sizes, 0.8, 0.1, 0.3, seed)
        np.fill_diagonal(w, 0.0)
        full = np.zeros((n, n))
        idx = np.sort(np.random.default_rng(seed).choice(n, size=w.shape[0], replace=False))
        full[np.ix_(idx, idx)] = w
        frames.append(full)
        valid.append(np.isin(np.arange(n), idx))
    got = spectra_torch(
        torch.from_numpy(np.stack(frames)), torch.from_numpy(np.stack(valid)), k_max, knn_fraction
    )
    for full, ok, (vals, vecs) in zip(frames, valid, got):
        idx = np.flatnonzero(ok)
        a = full[np.ix_(idx, idx)]
        ref_vals, ref_vecs = spectral_embedding(knn_sparsify(a, knn_count(idx.size, knn_fraction)), k_max)
        assert vals.shape == ref_vals.shape == (min(k_max + 1, idx.size),)
        np.testing.assert_allclose(vals, ref_vals, atol=1e-5)
        # compare the spanned subspaces, robust to sign and to rotation inside repeated eigenvalues
        proj = vecs @ vecs.T - ref_vecs @ ref_vecs.T
        assert np.abs(proj).max() < 1e-3
