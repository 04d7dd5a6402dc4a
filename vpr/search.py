"""Search primitives over positions (`pos`: 0..N-1 the version's images, N.. its live additions), as pure
functions of arrays, and `SearchView`: the read-only view of a loaded index that a backend is given.

A backend never sees the `Index`: it reads the view, which the index keeps current after every addition
and removal, and calls the functions here. The `exact` evaluation stage uses the same functions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import geo
from .bovw import InvertedFile
from .grow import SparseRows

Prior = tuple[float, float, float]  # (lat, lon, radius in metres): search only images within it
PRIOR_RADIUS_M = 1000.0  # the radius of a position prior given without one (CLI and HTTP)


def top_k(scores: np.ndarray, pos: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k best (scores, pos), best first, ties broken by the lower position (the evaluation convention)."""
    if 0 < k < len(scores) // 4:  # sort only what can make the top k: every score >= the k-th best
        kth = np.partition(scores, len(scores) - k)[len(scores) - k]
        if not np.isnan(kth):  # (NaN scores, which sort last, take the full sort)
            keep = np.nonzero(scores >= kth)[0]
            scores, pos = scores[keep], pos[keep]
    order = np.lexsort((pos, -scores))[:k]
    return scores[order].astype(np.float32), pos[order].astype(np.int64)


def within(latlon: np.ndarray, alive: np.ndarray, prior: Prior) -> np.ndarray:
    """Positions of the live images within a (lat, lon, radius_m) prior (unknown positions never are)."""
    lat, lon, radius_m = prior
    d = geo.haversine_m(lat, lon, latlon[:, 0], latlon[:, 1])
    return np.nonzero((np.nan_to_num(d, nan=np.inf) <= radius_m) & alive)[0]


def scan(vectors, live: np.ndarray, alive: np.ndarray, v: np.ndarray, k: int, allowed: np.ndarray):
    """Exact (scores, pos) of the k best among the allowed positions: vectors [N, d] of the version,
    live [L, d] of the additions (positions N..N+L-1)."""
    n = len(vectors)
    base, extra = allowed[allowed < n], allowed[allowed >= n]
    s = np.concatenate([np.asarray(vectors[base]) @ v, live[extra - n] @ v])
    cand = np.concatenate([base, extra])
    ok = alive[cand]
    return top_k(s[ok], cand[ok], k)


def merge_live(scores, pos, live: np.ndarray, alive: np.ndarray, v: np.ndarray, k: int):
    """The k best of a search over the version (scores, pos; pos -1 = none) and an exact scan of the live
    additions live [L, d] (the last L positions of alive), removed images left out."""
    keep = pos >= 0
    n = len(alive) - len(live)
    s = np.concatenate([scores[keep], live @ v])
    cand = np.concatenate([pos[keep], np.arange(n, n + len(live))])
    ok = alive[cand]
    return top_k(s[ok], cand[ok], k)


def bovw_scores(
    ivf: InvertedFile, live_bovw, alive: np.ndarray, words: np.ndarray, max_postings: int = 0
) -> np.ndarray:
    """Cosine similarity [N + L] of a query's visual words to every image: the inverted file for the
    version, the live additions' sparse matrix (vpr.grow.SparseRows) for them, one vectorised pass;
    removed images score 0. Query words whose posting lists are longer than max_postings (> 0) count for
    no image (InvertedFile.query_vector)."""
    s = ivf.scores(words, max_postings)
    if len(live_bovw):
        s = np.concatenate([s, live_bovw.scores(*ivf.query_vector(words, max_postings))])
    return np.where(alive, s, 0).astype(np.float32)


@dataclass
class SearchView:
    """What a backend may read of a loaded index. The index owns it and updates it in place after every
    change (live_*, removed, alive, latlon); a backend only reads it."""

    root: Path  # the index directory
    dir: Path  # the loaded version's directory
    conf: dict
    vectors: dict[str, np.ndarray]  # kind (vlad, learned) -> [N, d] of the version (memory-mapped)
    ivf: InvertedFile
    pos_of: Callable[[np.ndarray], np.ndarray]  # image ids -> positions (-1: not in the index)
    live_vectors: dict[str, np.ndarray] = field(default_factory=dict)  # kind -> [L, d] of the additions
    live_bovw: SparseRows = field(default_factory=lambda: SparseRows(0))  # (words, unit weights) per addition
    live_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [L]
    removed: frozenset = frozenset()  # removed image ids (version or live)
    alive: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [N + L]
    latlon: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # [N + L, 2], NaN = unknown

    @property
    def num_base(self) -> int:
        return len(self.ivf.norms)

    def kinds(self) -> list[str]:
        return list(self.vectors)

    def live_positions(self) -> list[int]:
        """Positions of the live additions that are not removed."""
        n = self.num_base
        return (n + np.nonzero(self.alive[n : n + len(self.live_ids)])[0]).tolist()


def bovw_search(view: SearchView, words: np.ndarray, k: int, prior: Prior | None, max_postings: int = 0):
    """(scores, pos) of the k images of highest BoVW cosine (> 0) in the index's own inverted file (the
    faiss backend's BoVW search, and Milvus's where the server cannot hold sparse vectors)."""
    s = bovw_scores(view.ivf, view.live_bovw, view.alive, words, max_postings)
    cand = np.nonzero(s > 0)[0]
    if prior is not None:
        cand = np.intersect1d(cand, within(view.latlon, view.alive, prior))
    return top_k(s[cand], cand, k)
