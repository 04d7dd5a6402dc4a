"""VLAD aggregation (Jegou et al. 2010, with intra-normalisation of Arandjelovic & Zisserman 2013) and
PCA-whitening learned on the database (Jegou & Chum 2012)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vocab import nearest


def l2n(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """L2-normalise along axis; zero vectors stay zero."""
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


def vlad(desc: np.ndarray, centroids: np.ndarray, assign: np.ndarray | None = None) -> np.ndarray:
    """[K * D] float32 VLAD of desc [N, D]: residual sums per centroid, intra-norm, signed sqrt, L2."""
    k, d = centroids.shape
    if len(desc) == 0:
        return np.zeros(k * d, np.float32)
    assign = nearest(desc, centroids) if assign is None else assign
    # residual sums per centroid: sum(x) - count * centroid, summed over descriptors sorted by centroid
    counts = np.bincount(assign, minlength=k)
    order = np.argsort(assign, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    v = np.zeros((k, d), np.float32)
    used = counts > 0
    v[used] = np.add.reduceat(desc[order].astype(np.float32), starts[used], axis=0)
    v -= counts[:, None].astype(np.float32) * centroids
    v = l2n(v, axis=1)
    v = np.sign(v) * np.sqrt(np.abs(v))
    return l2n(v.ravel()).astype(np.float32)


EXACT_MAX = 2048  # above this many samples and dimensions PCA is randomized


def _randomized_pca(xc: np.ndarray, dim: int, seed: int, oversample: int = 32, power_iters: int = 4):
    """(top dim eigenvalues of xc^T xc, their unit axes [D, dim]) by a randomized range finder with
    power iterations (Halko, Martinsson & Tropp 2011), in float32."""
    k = min(dim + oversample, *xc.shape)
    q = np.linalg.qr(xc @ np.random.default_rng(seed).standard_normal((xc.shape[1], k)).astype(np.float32))[0]
    for _ in range(power_iters):  # each pass sharpens the separation of the leading directions
        q = np.linalg.qr(xc.T @ q)[0]
        q = np.linalg.qr(xc @ q)[0]
    _, sv, vt = np.linalg.svd(q.T @ xc, full_matrices=False)
    return np.maximum(sv[:dim].astype(np.float64) ** 2, 1e-12), vt[:dim].T.astype(np.float64)


def _signed(axes: np.ndarray) -> np.ndarray:
    """Principal axes [D, dim] with each one's largest-magnitude component positive. An eigenvector's
    sign is arbitrary, and LAPACK's depends on its threads: without this, the same data indexed with one
    BLAS thread or two (a build in a process that answered queries first) gave other vectors, which
    rank the same."""
    rows = np.abs(axes).argmax(0)
    return axes * np.where(axes[rows, np.arange(axes.shape[1])] < 0, -1.0, 1.0)


def _exact_pca(xc: np.ndarray, dim: int):
    """(top dim eigenvalues of xc^T xc, their unit axes [D, dim]) from the smaller of the two Gram
    matrices (with fewer samples than dimensions, the eigenvectors of the N x N one, mapped back)."""
    gram_trick = xc.shape[0] < xc.shape[1]
    evals, evecs = np.linalg.eigh(xc @ xc.T if gram_trick else xc.T @ xc)
    order = np.argsort(evals)[::-1][:dim]
    evals, evecs = np.maximum(evals[order], 1e-12), evecs[:, order]
    return evals, ((xc.T @ evecs) / np.sqrt(evals) if gram_trick else evecs)


@dataclass
class PCAWhitening:
    """y = l2n(P (x - mean)): P [dim, D] holds the principal axes scaled by (eigenvalue + eps)^-1/2."""

    mean: np.ndarray
    proj: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, dim: int, eps_fraction: float = 0.05, seed: int = 0) -> PCAWhitening:
        """Fit on x [N, D]; dim is capped at N - 1; eps regularises the smallest eigenvalues.

        Exact (an eigendecomposition of the smaller of the two Gram matrices) while min(N, D) <=
        EXACT_MAX; above, a randomized range finder computes only the top dim axes: an exact 8192 x 8192
        eigendecomposition (64 x 128 VLAD at 10k+ images) alone takes ~75 s on 2 cores."""
        n, d = x.shape
        dim = max(1, min(dim, n - 1, d))
        if min(n, d) > EXACT_MAX:
            x = np.asarray(x, np.float32)
            mean = x.mean(0, dtype=np.float64).astype(np.float32)
            evals, axes = _randomized_pca(x - mean, dim, seed)
        else:
            x = np.asarray(x, np.float64)
            mean = x.mean(0)
            evals, axes = _exact_pca(x - mean, dim)
        evals, axes = evals / max(n - 1, 1), _signed(axes)
        scale = 1.0 / np.sqrt(evals + eps_fraction * evals.mean())
        return cls(mean.astype(np.float32), (axes * scale).T.astype(np.float32))

    @property
    def dim(self) -> int:
        return self.proj.shape[0]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """[N, D] or [D] -> whitened, L2-normalised [N, dim] or [dim]."""
        return l2n((np.asarray(x, np.float32) - self.mean) @ self.proj.T).astype(np.float32)
