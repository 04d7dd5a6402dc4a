"""ANN search over global descriptors: faiss indexes chosen by factory string (inner product on unit vectors)."""

from __future__ import annotations

import faiss
import numpy as np

from .errors import ConfigError
from .log import logger

AUTO_FLAT_MAX = 50_000  # below this an exact Flat index is fast enough and costs no recall


def resolve_factory(factory: str, n: int, d: int, pq_m: int = 64) -> str:
    """'auto' -> Flat for small databases, above AUTO_FLAT_MAX IVF with 4-bit fast-scan PQ codes (pq_m
    sub-quantizers, pq_m / 2 bytes a vector), which faiss scans with SIMD lookups: at 1M vectors the
    same probes cost a third of 8-bit PQ's, and the exact refinement restores the ranking (bench.run ann)."""
    if factory != "auto":
        return factory
    if n < AUTO_FLAT_MAX:
        return "Flat"
    nlist = int(2 ** round(np.log2(4 * np.sqrt(n))))
    m = next(m for m in range(pq_m, 0, -1) if d % m == 0)  # an odd d too (a PCA fitted on few images)
    if m < 8:  # a dimension with no useful split (a prime): exact vectors in the lists
        return f"IVF{nlist},Flat"
    return f"IVF{nlist},PQ{m}x4fs"


def make_index(factory: str, d: int) -> faiss.Index:
    """An empty inner-product faiss index from a factory string; a bad string is a ConfigError."""
    try:
        return faiss.index_factory(d, factory, faiss.METRIC_INNER_PRODUCT)
    except RuntimeError as exc:
        reason = str(exc).splitlines()[0].rsplit(": ", 1)[-1]  # faiss prefixes its C++ function and file
        raise ConfigError(f"invalid faiss factory string {factory!r}: {reason}") from None


def build(
    xb: np.ndarray,
    factory: str = "auto",
    nprobe: int | str = "auto",
    train_max: int = 200_000,
    seed: int = 0,
    pq_m: int = 64,
) -> faiss.Index:
    """A trained faiss index holding xb [N, d] float32 (ids = row numbers).

    nprobe 'auto' probes 1/12 of the inverted lists: at 1M vectors (4096 lists) 341, 0.85 ms a query on
    2 cores with recall@10 0.96 after refinement, where 256 lists found 0.946 and 32 lost half of the
    exact top-10 (bench.run ann). pq_m: the sub-quantizers of `auto`'s PQ codes (see resolve_factory)."""
    xb = np.ascontiguousarray(xb, np.float32)
    n, d = xb.shape
    resolved = resolve_factory(factory, n, d, pq_m)
    index = make_index(resolved, d)
    ivf = faiss.try_extract_index_ivf(index)
    ivf = faiss.downcast_index(ivf) if ivf is not None else None
    if isinstance(ivf, faiss.IndexIVFPQ):
        # polysemous codes are unused by our search and make training ~20x slower
        ivf.do_polysemous_training = False
    if not index.is_trained:
        rng = np.random.default_rng(seed)
        sample = xb if n <= train_max else xb[rng.choice(n, train_max, replace=False)]
        logger.info("training faiss %s on %d vectors", resolved, len(sample))
        index.train(sample)
    index.add(xb)
    ivf = faiss.try_extract_index_ivf(index)
    if nprobe == "auto":
        nprobe = max(16, ivf.nlist // 12) if ivf is not None else 1
    set_nprobe(index, int(nprobe))
    return index


def set_nprobe(index: faiss.Index, nprobe: int) -> None:
    """Set the probe count of an IVF index (no-op for other kinds)."""
    try:
        faiss.extract_index_ivf(index).nprobe = nprobe
    except RuntimeError:
        pass


def search(index: faiss.Index, xq: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(D [nq, k'], I [nq, k']) best first; k' = min(k, ntotal); -1 ids are dropped by the caller."""
    k = min(k, index.ntotal)
    if k <= 0:
        return np.zeros((len(xq), 0), np.float32), np.zeros((len(xq), 0), np.int64)
    return index.search(np.ascontiguousarray(xq, np.float32), k)


def search_refined(
    index: faiss.Index, xb: np.ndarray, xq: np.ndarray, k: int, factor: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """ANN candidates (k * factor), re-scored exactly against the stored vectors xb (may be a memmap);
    4-bit codes rank coarsely, so 20 candidates per answer (10 lost 4 points of recall@10 at 1M).

    A compressed index (32 B a vector) keeps the search in memory; reading a few hundred full vectors
    per query from disk restores the ranking of exact search at a small cost.
    """
    D, I = search(index, xq, k * factor if not isinstance(index, faiss.IndexFlat) else k)
    if isinstance(index, faiss.IndexFlat):
        return D, I
    outD, outI = (
        np.full((len(xq), min(k, I.shape[1])), -np.inf, np.float32),
        np.full((len(xq), min(k, I.shape[1])), -1),
    )
    for q in range(len(xq)):
        cand = np.sort(I[q][I[q] >= 0])  # in file order: the fewest pages of a memory-mapped xb
        s = np.asarray(xb[cand]) @ xq[q]
        order = np.lexsort((cand, -s))[: outI.shape[1]]
        outD[q, : len(order)], outI[q, : len(order)] = s[order], cand[order]
    return outD, outI


def exact_search(xb: np.ndarray, xq: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force inner-product search, the reference for the ANN index."""
    flat = faiss.IndexFlatIP(xb.shape[1])
    flat.add(np.ascontiguousarray(xb, np.float32))
    return search(flat, xq, k)
