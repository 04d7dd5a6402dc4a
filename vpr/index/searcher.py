"""Search over a loaded version and its live segment: through the configured backend (stage `ann`:
faiss or Milvus, vpr.backends), or by brute force over the stored vectors (stage `exact`, the reference
the evaluator measures the backend against). Answers are (scores, positions), best first."""

from __future__ import annotations

import threading

import faiss
import numpy as np

from .. import ann, search
from ..backends import SearchBackend
from ..search import Prior, SearchView


class Searcher:
    """The backend and the exact reference over one SearchView (which the index keeps up to date)."""

    def __init__(self, view: SearchView, backend: SearchBackend):
        self.view, self.backend = view, backend
        self._exact: dict[str, faiss.Index] = {}  # built on first use, once, whoever asks first
        self._building = threading.Lock()

    def global_search(self, kind: str, v: np.ndarray, k: int, stage: str = "ann", prior: Prior | None = None):
        """(scores, pos) of the k nearest global descriptors of a kind."""
        if stage == "ann":
            return self.backend.global_search(kind, v, k, prior)
        view = self.view
        if prior is not None:
            allowed = search.within(view.latlon, view.alive, prior)
            return search.scan(view.vectors[kind], view.live_vectors[kind], view.alive, v, k, allowed)
        D, I = ann.search(self._exact_index(kind), v[None], k + len(view.removed))
        return search.merge_live(D[0], I[0], view.live_vectors[kind], view.alive, v, k)

    def _exact_index(self, kind: str) -> faiss.Index:
        with self._building:  # concurrent readers: one builds it, the others wait for it
            if kind not in self._exact:
                self._exact[kind] = ann.build(np.asarray(self.view.vectors[kind]), "Flat")
            return self._exact[kind]

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None = None, max_postings: int = 0):
        """(scores, pos) of the k images of highest BoVW cosine similarity (> 0); the query's words of
        posting lists longer than max_postings (> 0) left out."""
        return self.backend.bovw_search(words, k, prior, max_postings)

    def problem(self) -> str | None:
        """Why searches would fail right now (the backend's view), or None."""
        return self.backend.problem()

    def close(self) -> None:
        self.backend.close()
