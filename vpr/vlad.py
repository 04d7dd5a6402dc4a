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


@dataclass
class PCAWhitening:
    """y = l2n(P (x - mean)): P [dim, D] holds the principal axes scaled by (eigenvalue + eps)^-1/2."""

    mean: np.ndarray
    proj: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, dim: int, eps_fraction: float = 0.05) -> PCAWhitening:
        """Fit on x [N, D]; dim is capped at N - 1; eps regularises the smallest eigenvalues."""
        x = np.asarray(x, np.float64)
        dim = max(1, min(dim, x.shape[0] - 1, x.shape[1]))
        mean = x.mean(0)
        xc = x - mean
        if x.shape[0] < x.shape[1]:  # Gram trick: eigenvectors of the N x N matrix
            evals, evecs = np.linalg.eigh(xc @ xc.T)
            order = np.argsort(evals)[::-1][:dim]
            evals, u = np.maximum(evals[order], 1e-12), evecs[:, order]
            axes = (xc.T @ u) / np.sqrt(evals)
        else:
            evals, evecs = np.linalg.eigh(xc.T @ xc)
            order = np.argsort(evals)[::-1][:dim]
            evals, axes = np.maximum(evals[order], 1e-12), evecs[:, order]
        evals = evals / max(len(x) - 1, 1)
        scale = 1.0 / np.sqrt(evals + eps_fraction * evals.mean())
        return cls(mean.astype(np.float32), (axes * scale).T.astype(np.float32))

    @property
    def dim(self) -> int:
        return self.proj.shape[0]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """[N, D] or [D] -> whitened, L2-normalised [N, dim] or [dim]."""
        return l2n((np.asarray(x, np.float32) - self.mean) @ self.proj.T).astype(np.float32)
