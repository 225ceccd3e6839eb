"""Spectral-clustering math shared by `cluster` and the baselines (maskcut, odin).

Pure numpy/scipy on one affinity matrix at a time; no stage contract here. The batched
torch form of `choose_k`'s graph and spectrum (`spectra_torch`) is what `cluster` runs on
an accelerator; tests/stages/test_spectral.py checks it against the numpy functions.
The normalised Laplacian is L = I - D^-1/2 W D^-1/2 (von Luxburg 2007, "L_sym");
its smallest eigenpairs are the largest of M = D^-1/2 W D^-1/2, which
`scipy.linalg.eigh(subset_by_index=...)` computes without a full decomposition.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from sklearn.cluster import KMeans


def minmax(a: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Scale `a` to [0, 1] by its min and max (over `mask` where given); a constant array maps to 0."""
    vals = a[mask] if mask is not None else a
    if vals.size == 0:
        return np.zeros_like(a)
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo <= 0:
        return np.zeros_like(a)
    return (a - lo) / (hi - lo)


def knn_sparsify(affinity: np.ndarray, k: int) -> np.ndarray:
    """Keep each node's `k` strongest edges, symmetrised by max (a mutual-or kNN graph).

    A dense affinity (every rollout entry > 0) has a near-uniform degree, so its
    Laplacian's first eigengap dominates and the eigengap picks k = 1. Cutting each
    row to its nearest neighbours leaves weak links between objects and restores
    gaps at the true k (von Luxburg 2007, section 2.2). k <= 0 or k >= n-1: unchanged.
    """
    w = np.asarray(affinity, dtype=np.float64)
    n = w.shape[0]
    if k <= 0 or k >= n - 1:
        return w
    off = w.copy()
    np.fill_diagonal(off, -np.inf)
    nearest = np.argpartition(-off, k - 1, axis=1)[:, :k]
    mask = np.zeros(w.shape, dtype=bool)
    mask[np.arange(n)[:, None], nearest] = True
    mask |= mask.T
    np.fill_diagonal(mask, False)
    return np.where(mask, w, 0.0)


KNN_MIN = 5  # fewest neighbours a sparsified graph keeps per node


def knn_count(n: int, fraction: float) -> int:
    """Neighbours kept per node: `fraction` of the n nodes, at least KNN_MIN; 0 (dense) when fraction is 0.

    Scaling with n keeps the graph's locality the same whether background removal
    kept 40 patches or 200, so one default serves every scene.
    """
    if fraction <= 0:
        return 0
    return max(KNN_MIN, round(fraction * n))


def spectral_embedding(affinity: np.ndarray, k_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Smallest k_max+1 eigenpairs of the normalised Laplacian of a symmetric non-negative affinity.

    Returns (eigvals ascending, shape (m,), eigvecs (n, m)) with m = min(k_max + 1, n); eigvals
    lie in [0, 2]. The eigenvectors are those of L_sym (the NJW embedding before row
    normalisation). One more eigenpair than k_max is returned so the eigengap at k_max exists.
    """
    w = np.asarray(affinity, dtype=np.float64)
    n = w.shape[0]
    if w.ndim != 2 or w.shape[1] != n:
        raise ValueError(f"affinity must be square, got shape {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError("affinity has non-finite values")
    if n == 0:
        return np.zeros(0), np.zeros((0, 0))
    m = min(k_max + 1, n)
    deg = w.sum(axis=1)
    # An isolated node (degree 0) has no edges to normalise; a tiny degree keeps it its own component.
    inv_sqrt = 1.0 / np.sqrt(np.maximum(deg, 1e-12))
    sym = w * inv_sqrt[:, None] * inv_sqrt[None, :]
    # float32 halves the O(n^3) tridiagonal reduction that dominates (~50 vs ~75 ms at n=784
    # on 2 cores); eigenvalues agree to ~1e-6, far below any eigengap worth acting on.
    sym = (0.5 * (sym + sym.T)).astype(np.float32)
    vals, vecs = scipy.linalg.eigh(sym, subset_by_index=[n - m, n - 1], driver="evr")
    vals, vecs = vals.astype(np.float64), vecs.astype(np.float64)
    # Largest of M, descending -> smallest of L = I - M, ascending.
    vals = np.clip(1.0 - vals[::-1], 0.0, 2.0)
    return vals, vecs[:, ::-1]


def eigengap_k(eigvals: np.ndarray, k_min: int, k_max: int) -> int:
    """Number of clusters by the eigengap heuristic: argmax_k (λ_{k+1} - λ_k) over k in [k_min, k_max].

    `eigvals` ascending (λ_1 = eigvals[0]). k is capped by what the spectrum supports
    (len(eigvals) - 1 gaps); ties go to the smaller k.
    """
    if k_min < 1 or k_min > k_max:
        raise ValueError(f"need 1 <= k_min <= k_max, got k_min={k_min}, k_max={k_max}")
    ev = np.asarray(eigvals, dtype=np.float64)
    if ev.size == 0:
        return 0
    hi = min(k_max, ev.size - 1)
    if hi < k_min:
        return min(k_min, ev.size)
    ks = np.arange(k_min, hi + 1)
    gaps = ev[ks] - ev[ks - 1]
    return int(ks[int(np.argmax(gaps))])


def embed_rows(eigvecs: np.ndarray, k: int) -> np.ndarray:
    """NJW embedding: the first k eigenvectors, each row scaled to unit length."""
    u = eigvecs[:, :k]
    norms = np.linalg.norm(u, axis=1, keepdims=True)
    return u / np.maximum(norms, 1e-12)


def kmeans_labels(x: np.ndarray, k: int, seed: int, n_init: int = 4) -> np.ndarray:
    """Deterministic k-means labels (0..k-1) for the rows of `x`."""
    if k <= 1 or x.shape[0] <= 1:
        return np.zeros(x.shape[0], dtype=np.int64)
    k = min(k, x.shape[0])
    km = KMeans(n_clusters=k, n_init=n_init, random_state=seed)
    return km.fit_predict(x).astype(np.int64)


def choose_k(
    affinity: np.ndarray, k_min: int, k_max: int, knn_fraction: float
) -> tuple[int, np.ndarray, np.ndarray]:
    """The k rule SOFT's `cluster` and the ODIN baseline share: eigengap of the normalised
    Laplacian of the kNN-sparsified affinity within [k_min, k_max].

    Returns (k, eigenvalues ascending (<= k_max + 1), eigenvectors of the sparsified graph).
    """
    graph = knn_sparsify(affinity, knn_count(affinity.shape[0], knn_fraction))
    vals, vecs = spectral_embedding(graph, k_max)
    return eigengap_k(vals, k_min, k_max), vals, vecs


def spectral_clusters(
    affinity: np.ndarray, k_min: int, k_max: int, seed: int = 0, n_init: int = 4, knn_fraction: float = 0.0
) -> tuple[np.ndarray, int, np.ndarray]:
    """Spectral clustering with k from `choose_k`: labels (n,) in 0..k-1, k, and the
    leading Laplacian eigenvalues (ascending, at most k_max + 1) the eigengap chose k from."""
    n = affinity.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0, np.zeros(0)
    k, vals, vecs = choose_k(affinity, k_min, k_max, knn_fraction)
    labels = kmeans_labels(embed_rows(vecs, k), k, seed, n_init)
    return labels, int(labels.max()) + 1, vals


def spectra_torch(
    affinity: torch.Tensor, valid: torch.Tensor, k_max: int, knn_fraction: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`knn_sparsify` and `spectral_embedding` for a batch of frames at once, on the tensors' device.

    affinity (B, N, N) float64; valid (B, N) bool marks each frame's nodes
    (the kept patches). Returns, per frame, (eigvals ascending (m,), eigvecs (n, m)) over its
    valid nodes as `spectral_embedding` gives them, m = min(k_max + 1, n). Invalid nodes are
    disconnected and given M-eigenvalue -2, below any of a normalised adjacency's ([-1, 1]), so
    the batch's one `eigh` returns each frame's own spectrum.
    """
    b, n, _ = affinity.shape
    device = affinity.device
    counts = valid.sum(1).tolist()
    pair = valid[:, :, None] & valid[:, None, :]
    eye = torch.eye(n, dtype=torch.bool, device=device)
    w = torch.where(pair, affinity, 0.0)  # a dense graph keeps its diagonal, as spectral_embedding does
    ks = torch.tensor([knn_count(c, knn_fraction) for c in counts], device=device)
    sparse = (ks > 0) & (ks < torch.tensor(counts, device=device) - 1)
    if bool(sparse.any()):
        k_top = int(ks[sparse].max())
        strongest = torch.where(pair & ~eye, w, -torch.inf).topk(k_top, dim=2).indices  # (B, N, k_top)
        within = (torch.arange(k_top, device=device)[None, :] < ks[:, None])[:, None, :].expand_as(strongest)
        mask = torch.zeros(b, n, n, dtype=torch.bool, device=device).scatter_(2, strongest, within)
        mask = (mask | mask.transpose(1, 2)) & pair & ~eye
        w = torch.where(sparse[:, None, None] & ~mask, 0.0, w)
    inv_sqrt = 1.0 / torch.sqrt(torch.clamp(w.sum(2), min=1e-12))
    sym = w * inv_sqrt[:, :, None] * inv_sqrt[:, None, :]
    sym = (0.5 * (sym + sym.transpose(1, 2))).float()  # float32, as spectral_embedding
    sym = sym - 2.0 * torch.diag_embed((~valid).float())
    vals, vecs = torch.linalg.eigh(sym)  # ascending
    vals, vecs = vals.double().cpu().numpy(), vecs.double().cpu().numpy()
    valid_np = valid.cpu().numpy()
    out = []
    for i, c in enumerate(counts):
        m = min(k_max + 1, c)
        idx = np.flatnonzero(valid_np[i])
        top = slice(n - 1, n - 1 - m, -1) if n - 1 - m >= 0 else slice(n - 1, None, -1)
        out.append((np.clip(1.0 - vals[i, top], 0.0, 2.0), vecs[i][idx][:, top]))
    return out
