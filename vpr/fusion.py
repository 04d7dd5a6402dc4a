"""The `fused` method's rank fusion: weighted reciprocal-rank fusion of the retrieval streams (its weights,
k and depth are query options: vpr.options, query.fusion)."""

from __future__ import annotations

import numpy as np


def rrf(
    rankings: list[np.ndarray], k: float, weights: list[float] | None = None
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
