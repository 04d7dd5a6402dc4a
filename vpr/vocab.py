"""Visual vocabularies trained with faiss k-means: flat (VLAD, 64 words) or a two-level tree (BoVW, 65,536).

The tree (Nister & Stewenius 2006) quantises in two steps of K1 and K2 distances instead of K1*K2,
which keeps training and assignment of a 65k-word vocabulary practical on two cores.
"""

from __future__ import annotations

import faiss
import numpy as np
from faiss.contrib.ivf_tools import add_preassigned
from tqdm import tqdm

from .log import logger

FAR = 1e6  # coordinate of padding leaves that can never be the nearest


def kmeans(x: np.ndarray, k: int, niter: int = 20, seed: int = 0) -> np.ndarray:
    """[k, d] centroids of x [n, d] float32 (faiss k-means; n >= k)."""
    x = np.ascontiguousarray(x, np.float32)
    if len(x) < k:
        raise ValueError(f"k-means needs at least {k} points, got {len(x)}")
    km = faiss.Kmeans(
        x.shape[1],
        k,
        niter=niter,
        seed=seed,
        verbose=False,
        max_points_per_centroid=256,
        min_points_per_centroid=1,
    )
    km.train(x)
    return km.centroids.copy()


def nearest(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Index [n] of the nearest centroid for each row of x (exact L2)."""
    if len(x) == 0:
        return np.zeros(0, np.int64)
    index = faiss.IndexFlatL2(centroids.shape[1])
    index.add(np.ascontiguousarray(centroids, np.float32))
    return index.search(np.ascontiguousarray(x, np.float32), 1)[1][:, 0]


class TreeVocabulary:
    """K1 x K2 words: top [K1, D] centroids and leaves [K1, K2, D]; word id = top * K2 + leaf."""

    def __init__(self, top: np.ndarray, leaves: np.ndarray):
        if (
            top.ndim != 2
            or leaves.ndim != 3
            or leaves.shape[0] != top.shape[0]
            or leaves.shape[2] != top.shape[1]
        ):
            raise ValueError(f"bad vocabulary shapes top {top.shape}, leaves {leaves.shape}")
        self.top = np.ascontiguousarray(top, np.float32)
        self.leaves = np.ascontiguousarray(leaves, np.float32)
        self._index = self._tree_index()

    @property
    def size(self) -> int:
        return self.leaves.shape[0] * self.leaves.shape[1]

    @classmethod
    def train(cls, x: np.ndarray, k1: int, k2: int, niter: int = 15, seed: int = 0) -> TreeVocabulary:
        """Train on descriptors x [n, D]; top clusters with fewer points than k2 get padding leaves."""
        # ~800 points per top centroid are plenty; the leaves below use every descriptor
        top = kmeans(x[: max(k1 * 800, 1)], k1, niter, seed)
        assign = nearest(x, top)
        leaves = np.full((k1, k2, x.shape[1]), FAR, np.float32)
        for c in tqdm(range(k1), desc="vocabulary", unit="cluster"):
            pts = x[assign == c]
            k = min(k2, len(pts))
            if k == 0:
                continue
            leaves[c, :k] = pts[:k] if k == len(pts) else kmeans(pts, k, niter, seed + c + 1)
        logger.info("trained a %dx%d = %d-word vocabulary on %d descriptors", k1, k2, k1 * k2, len(x))
        return cls(top, leaves)

    def _tree_index(self) -> faiss.IndexIVFFlat:
        """The tree as a faiss IVF index: the top level is the coarse quantizer, each inverted list holds
        its cluster's leaves with their word ids, so a search with nprobe 1 is the tree descent."""
        k1, k2, d = self.leaves.shape
        quantizer = faiss.IndexFlatL2(d)
        quantizer.add(self.top)
        index = faiss.IndexIVFFlat(quantizer, d, k1, faiss.METRIC_L2)
        index.is_trained = True
        real = (self.leaves[..., 0] < FAR / 2).ravel()  # padding leaves are left out
        ids = np.nonzero(real)[0].astype(np.int64)
        add_preassigned(index, self.leaves.reshape(-1, d)[ids], ids // k2, ids)
        index.nprobe = 1
        self._quantizer = quantizer  # the index does not own it: keep it alive
        return index

    def assign(self, x: np.ndarray) -> np.ndarray:
        """Word id [n] int32 of each descriptor of x [n, D]: nearest top centroid, then its nearest leaf."""
        if len(x) == 0:
            return np.zeros(0, np.int32)
        return self._index.search(np.ascontiguousarray(x, np.float32), 1)[1][:, 0].astype(np.int32)


def tree_shape(num_words: int, num_descriptors: int, min_points_per_word: int = 8) -> tuple[int, int]:
    """(K1, K2) with K1 * K2 close to num_words, shrunk when there are too few descriptors to train them."""
    words = min(num_words, max(16, num_descriptors // min_points_per_word))
    k1 = max(4, int(np.sqrt(words)))
    return k1, max(1, words // k1)
