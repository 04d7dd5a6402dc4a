"""The `fused` method's rank fusion: weighted reciprocal-rank fusion of the retrieval streams."""

from __future__ import annotations

import numpy as np

RRF_K = 60  # reciprocal-rank fusion constant (Cormack et al. 2009)
# Every stream's list is fused at this depth whatever top_k or the shortlist, so a query's answer never
# depends on how many results are asked for.
FUSE_DEPTH = 100
# Stream weights in `fused`, from measured reliability (README, "Quality"): on real photos the learned
# descriptor is far ahead, so the local-feature streams only break its near-ties (with a small k the top
# ranks dominate); without it (--no-cnn) BoVW and VLAD weigh the same, with the classic k.
FUSION_WEIGHTS = {"netvlad": 1.0, "bovw": 0.1, "vlad": 0.1}
FUSION_K = 10


def rrf(
    rankings: list[np.ndarray], k: int = RRF_K, weights: list[float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted reciprocal-rank fusion of rankings of positions: score(pos) = sum over the rankings of
    w / (k + rank), rank from 1; (scores, pos) best first, ties by the lower position."""
    scores: dict[int, float] = {}
    for ranking, w in zip(rankings, weights or [1.0] * len(rankings)):
        for rank, p in enumerate(ranking.tolist(), start=1):
            scores[p] = scores.get(p, 0.0) + w / (k + rank)
    if not scores:
        return np.zeros(0, np.float32), np.zeros(0, np.int64)
    pos = np.array(list(scores), np.int64)
    s = np.array(list(scores.values()), np.float32)
    order = np.lexsort((pos, -s))
    return s[order], pos[order]
