"""The embedded backend: a faiss index per global descriptor kind (KIND/ann.faiss, refined with the
memory-mapped full vectors) and the BoVW inverted file of the index directory; live additions are
scanned exactly, removals masked."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from .. import ann, kinds, search
from ..errors import VprIndexError
from ..search import Prior
from .base import SearchBackend


class FaissBackend(SearchBackend):
    name = "faiss"

    def __init__(self, view, section: dict):
        super().__init__(view, section)
        self.ann = {}
        for kind in view.kinds():
            path = view.dir / kinds.stored(kind) / "ann.faiss"
            try:
                self.ann[kind] = faiss.read_index(str(path))
            except RuntimeError as exc:
                raise VprIndexError(f"{path}: unreadable faiss index ({exc})") from None
            if self.ann[kind].ntotal != view.num_base:
                raise VprIndexError(f"{path}: holds {self.ann[kind].ntotal} vectors, not {view.num_base}")

    @classmethod
    def create(cls, conf, index_dir, staging, ids, latlon, vectors, bovw) -> dict:
        for kind, x in vectors.items():
            # a model kind has the learned section's faiss options, VLAD its own
            model = kinds.get(kind).source == "model"
            own = conf["learned"] if model else conf["vlad"]
            pq_m = max(64, x.shape[1] // 8) if model else 64
            index = ann.build(x, own["factory"], own["nprobe"], seed=conf["seed"], pq_m=pq_m)
            faiss.write_index(index, str(Path(staging) / kinds.stored(kind) / "ann.faiss"))
        return {"name": cls.name}

    def global_search(self, kind: str, v: np.ndarray, k: int, prior: Prior | None):
        view = self.view
        if prior is not None:  # few images near a prior: score them exactly
            allowed = search.within(view.latlon, view.alive, prior)
            return search.scan(view.vectors[kind], view.live_vectors[kind], view.alive, v, k, allowed)
        D, I = ann.search_refined(self.ann[kind], view.vectors[kind], v[None], k + len(view.removed))
        return search.merge_live(D[0], I[0], view.live_vectors[kind], view.alive, v, k)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None, max_postings: int = 0):
        return search.bovw_search(self.view, words, k, prior, max_postings)

    def describe(self) -> str:
        return "faiss " + ", ".join(f"{k} {type(a).__name__}" for k, a in self.ann.items())
