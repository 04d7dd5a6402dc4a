"""Bag of visual words with tf-idf and an inverted file held in compact (memory-mappable) arrays.

Postings are stored per word as (image id int32, term frequency uint8): 5 bytes a posting. Weights are
derived at query time, so the score equals the dot product of L2-normalised tf-idf vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_TF = 255


def term_counts(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unique words, counts) of one image's visual words."""
    w, c = np.unique(np.asarray(words, np.int64), return_counts=True)
    return w, np.minimum(c, MAX_TF)


def tf_weight(counts: np.ndarray, sqrt_tf: bool) -> np.ndarray:
    """Term-frequency weight; sqrt tf damps bursty (repeated) words (Jegou et al. 2009)."""
    counts = counts.astype(np.float32)
    return np.sqrt(counts) if sqrt_tf else counts


def idf_of(df: np.ndarray, n: int) -> np.ndarray:
    """idf [V] float32 of document frequencies df [V] over n images (0 for a word no image has)."""
    return np.where(df > 0, np.log(max(n, 1) / np.maximum(df, 1)), 0).astype(np.float32)


def tfidf_vector(words: np.ndarray, idf: np.ndarray, sqrt_tf: bool) -> tuple[np.ndarray, np.ndarray]:
    """(unique words, L2-normalised tf-idf weights float32) of one image's visual words: the vector a
    query is scored with and a live addition is stored as."""
    w, c = term_counts(words)
    weight = tf_weight(c, sqrt_tf) * idf[w]
    keep = weight > 0
    w, weight = w[keep], weight[keep]
    norm = np.linalg.norm(weight)
    return w, (weight / norm if norm > 0 else weight).astype(np.float32)


@dataclass
class InvertedFile:
    """ptr [V+1] int64, ids [nnz] int32, tf [nnz] uint8, idf [V] float32, norms [N] float32."""

    ptr: np.ndarray
    ids: np.ndarray
    tf: np.ndarray
    idf: np.ndarray
    norms: np.ndarray
    sqrt_tf: bool = False

    @property
    def num_images(self) -> int:
        return len(self.norms)

    @classmethod
    def build(
        cls,
        words_per_image: list[np.ndarray],
        vocab_size: int,
        sqrt_tf: bool = False,
        stop_fraction: float = 0.0,
    ) -> InvertedFile:
        """Index images given their word arrays; the stop_fraction most frequent words are dropped."""
        n = len(words_per_image)
        counted = [term_counts(w) for w in words_per_image]
        all_w = np.concatenate([w for w, _ in counted]) if n else np.zeros(0, np.int64)
        all_c = np.concatenate([c for _, c in counted]) if n else np.zeros(0, np.int64)
        all_i = np.repeat(np.arange(n, dtype=np.int32), [len(w) for w, _ in counted])
        df = np.bincount(all_w, minlength=vocab_size)
        idf = idf_of(df, n)
        if stop_fraction > 0:
            used = np.nonzero(df)[0]
            n_stop = int(len(used) * stop_fraction)
            idf[used[np.argsort(-df[used], kind="stable")[:n_stop]]] = 0
        keep = idf[all_w] > 0
        all_w, all_c, all_i = all_w[keep], all_c[keep], all_i[keep]
        order = np.lexsort((all_i, all_w))
        ptr = np.zeros(vocab_size + 1, np.int64)
        ptr[1:] = np.cumsum(np.bincount(all_w, minlength=vocab_size))
        weights = tf_weight(all_c, sqrt_tf) * idf[all_w]
        norms = np.sqrt(np.bincount(all_i, weights=weights**2, minlength=n)).astype(np.float32)
        return cls(ptr, all_i[order].astype(np.int32), all_c[order].astype(np.uint8), idf, norms, sqrt_tf)

    def query_vector(self, words: np.ndarray, max_postings: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(words, weights) of the L2-normalised tf-idf vector of a query; max_postings (> 0) leaves out
        the words whose posting lists are longer: the commonest words of a large database, of the lowest
        idf, which are most of a walk's cost (what is left scores as before, a partial cosine)."""
        qw, qv = tfidf_vector(words, np.asarray(self.idf), self.sqrt_tf)
        if max_postings > 0:
            keep = self.ptr[qw + 1] - self.ptr[qw] <= max_postings
            qw, qv = qw[keep], qv[keep]
        return qw, qv

    def scores(self, words: np.ndarray, max_postings: int = 0) -> np.ndarray:
        """Cosine similarity [N] to every database image, walking only the query words' posting lists
        (none longer than max_postings, when > 0: see query_vector)."""
        qw, qv = self.query_vector(words, max_postings)
        out = np.zeros(self.num_images, np.float32)
        if len(qw) == 0:
            return out
        starts, ends = self.ptr[qw], self.ptr[qw + 1]
        lengths = ends - starts
        total = int(lengths.sum())
        if total == 0:
            return out
        # flat positions of all postings of the query words, without a Python loop per word
        offs = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + np.arange(total)
        ids = self.ids[offs]
        contrib = np.repeat(qv * self.idf[qw], lengths) * tf_weight(self.tf[offs], self.sqrt_tf)
        out = np.bincount(ids, weights=contrib, minlength=self.num_images).astype(np.float32)
        return np.divide(out, self.norms, out=np.zeros_like(out), where=self.norms > 0)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"ptr": self.ptr, "ids": self.ids, "tf": self.tf, "idf": self.idf, "norms": self.norms}
