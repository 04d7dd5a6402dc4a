"""An image described with an index's own models: local features, words, VLAD and the learned
descriptor, as the query pipeline (`vpr.retrieval`) and additions (`vpr.index.additions`) need them."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .encode import encode, extract_local


@dataclass(frozen=True)
class QueryFeatures:
    """What one image is to the index: its own data, never changed by a query that reads it."""

    kpts: np.ndarray
    desc: np.ndarray
    words: np.ndarray
    vlad: np.ndarray  # PCA-whitened [dim]
    learned: np.ndarray | None = None  # the learned descriptor [dim'], when the index has one
    image: np.ndarray | None = None  # the decoded image, for the tie-break's XFeat (extracted on demand)


def describe(index, img: np.ndarray) -> tuple[QueryFeatures, dict[str, float]]:
    """Features of an image (BGR [H, W, 3] or grayscale [H, W]; local features see grey, the learned
    descriptor colour) by index's extractor, codebooks and model, with per-step timings (ms)."""
    t0 = time.perf_counter()
    kpts, desc = extract_local(index.extractor, img)
    t1 = time.perf_counter()
    e = encode(kpts, desc, index.books)
    v = index.books.pca(e.vlad) if len(kpts) else np.zeros(index.books.pca.dim, np.float32)
    t2 = time.perf_counter()
    timings = {"extract": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3}
    learned = None
    if index.learned is not None:  # the CNN does not need keypoints: a blank wall still gets one
        learned = index.learned([img])[0]
        timings["learned"] = (time.perf_counter() - t2) * 1e3
    return QueryFeatures(kpts, desc, e.words, v, learned, img), timings
