"""An image described with an index's own models: local features, words, VLAD and each model kind's
descriptor (vpr.kinds), as the query pipeline (`vpr.retrieval`) and additions (`vpr.index.additions`) need them."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .encode import encode, extract_local


@dataclass(frozen=True)
class QueryFeatures:
    """What one image is to the index: its own data, never changed by a query that reads it."""

    kpts: np.ndarray
    desc: np.ndarray
    words: np.ndarray
    vlad: np.ndarray  # PCA-whitened [dim]
    descriptors: dict[str, np.ndarray] = field(default_factory=dict)  # model kind -> [dim'] (vpr.kinds)
    image: np.ndarray | None = None  # the decoded image, for the tie-break's XFeat (extracted on demand)

    @property
    def learned(self) -> np.ndarray | None:
        """The learned kind's descriptor, when the index has one (the tie-break's near-ties are its)."""
        return self.descriptors.get("learned")

    def vector(self, kind: str) -> np.ndarray | None:
        """The global descriptor of a kind (vlad, or a model kind; None: the index has no such kind)."""
        return self.vlad if kind == "vlad" else self.descriptors.get(kind)


def describe(index, img: np.ndarray) -> tuple[QueryFeatures, dict[str, float]]:
    """Features of an image (BGR [H, W, 3] or grayscale [H, W]; local features see grey, the model kinds
    colour) by index's extractor, codebooks and models, with per-step timings (ms)."""
    t0 = time.perf_counter()
    kpts, desc = extract_local(index.extractor, img)
    t1 = time.perf_counter()
    e = encode(kpts, desc, index.books)
    v = index.books.pca(e.vlad) if len(kpts) else np.zeros(index.books.pca.dim, np.float32)
    t2 = time.perf_counter()
    timings = {"extract": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3}
    descriptors = {}
    for kind, enc in index.encoders.items():  # a CNN does not need keypoints: a blank wall still gets one
        t = time.perf_counter()
        descriptors[kind] = enc([img])[0]
        timings[kind] = (time.perf_counter() - t) * 1e3
    return QueryFeatures(kpts, desc, e.words, v, descriptors, img), timings
