"""A learned whitening of the fine-tuned descriptor, fitted on the training split's positive pairs.

Supervised whitening as Radenovic et al. learn it for retrieval (TPAMI 2018, "learned whitening"):
the covariance of the differences between matching descriptors (C_s, a query and each of its potential
positives) is whitened away, so the directions in which the same place varies (season, light, a few
metres of viewpoint) count for little; then the whitened training descriptors are rotated onto their
principal axes. x -> l2n(P (x - m)), P = eig(C_s^-1/2 C_d C_s^-1/2)^T C_s^-1/2, with C_d the
covariance of the training descriptors about their mean m. Every dimension is kept, so the index's
dimension does not change, and then the rotation changes no similarity: P = C_s^-1/2 is what is fitted.

With a few hundred pairs in 1,920 dimensions C_s is far from full rank: its eigenvalues are shrunk
towards their mean (C_s + s * mean(eig) I). The shrinkage is chosen on the validation stretch among
SHRINKAGE, and the whitening is kept only when it validates better than the descriptor without it.
"""

from __future__ import annotations

import numpy as np

SHRINKAGE = (0.5, 1.0, 2.0, 4.0)


def fit(differences: np.ndarray, descriptors: np.ndarray) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """{shrinkage: (mean [D], projection [D, D])} for every SHRINKAGE: differences [P, D] of the
    training pairs, descriptors [N, D] the training images'. With every dimension kept the rotation onto
    the principal axes changes no similarity (P^T P = C_s^-1 whatever the rotation), so the projection
    is C_s^-1/2 itself: one eigendecomposition for all shrinkages."""
    x = np.asarray(descriptors, np.float64)
    dif = np.asarray(differences, np.float64)
    mean = x.mean(0)
    w, v = np.linalg.eigh(dif.T @ dif / max(len(dif), 1))
    w = np.maximum(w, 0.0)
    out = {}
    for s in SHRINKAGE:
        proj = (v / np.sqrt(w + s * max(w.mean(), 1e-12))) @ v.T
        out[s] = (mean.astype(np.float32), proj.astype(np.float32))
    return out
