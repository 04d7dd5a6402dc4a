"""The embedded backend: a faiss index per global descriptor kind (KIND/ann.faiss, refined with the
memory-mapped full vectors) and the BoVW inverted file of the index directory; live additions are
scanned exactly, removals masked."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from .. import ann
from ..errors import IndexError_
from .base import Prior, SearchBackend


class FaissBackend(SearchBackend):
    name = "faiss"

    def __init__(self, index, section: dict):
        super().__init__(index, section)
        self.ann = {}
        for kind in index.globals:
            path = index.dir / kind / "ann.faiss"
            try:
                self.ann[kind] = faiss.read_index(str(path))
            except RuntimeError as exc:
                raise IndexError_(f"{path}: unreadable faiss index ({exc})") from None
            if self.ann[kind].ntotal != index.num_base:
                raise IndexError_(f"{path}: holds {self.ann[kind].ntotal} vectors, not {index.num_base}")

    @classmethod
    def create(cls, conf, index_dir, staging, ids, positions, vectors, bovw) -> dict:
        for kind, x in vectors.items():
            index = ann.build(x, conf["vlad"]["factory"], conf["vlad"]["nprobe"], seed=conf["seed"])
            faiss.write_index(index, str(Path(staging) / kind / "ann.faiss"))
        return {"name": cls.name}

    def global_search(self, kind: str, v: np.ndarray, k: int, prior: Prior | None):
        idx = self.index
        if prior is not None:  # few images near a prior: score them exactly
            return idx.scan(kind, v, k, idx.within(prior))
        D, I = ann.search_refined(
            self.ann[kind], idx.globals[kind].vectors, v[None], k + len(idx.live.removed)
        )
        return idx.merge_live(kind, v, D[0], I[0], k)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None):
        s = self.bovw_scores(words)
        cand = np.nonzero(s > 0)[0]
        if prior is not None:
            cand = np.intersect1d(cand, self.index.within(prior))
        return ann.top_k(s[cand], cand, k)

    def bovw_scores(self, words: np.ndarray) -> np.ndarray:
        """Cosine similarity [N + live] of a query's words to every image (removed ones score 0)."""
        idx = self.index
        s = idx.ivf.scores(words)
        if idx.live.bovw:
            qw, qv = idx.ivf.query_vector(words)
            lookup = dict(zip(qw.tolist(), qv.tolist()))
            extra = [
                sum(lookup.get(w, 0.0) * v for w, v in zip(lw.tolist(), lv.tolist()))
                for lw, lv in idx.live.bovw
            ]
            s = np.concatenate([s, np.array(extra, np.float32)])
        return np.where(idx.alive, s, 0).astype(np.float32)

    def describe(self) -> str:
        return "faiss " + ", ".join(f"{k} {type(a).__name__}" for k, a in self.ann.items())
