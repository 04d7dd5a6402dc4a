"""Weak supervision from GPS: potential positives (<= 10 m), definite negatives (> 25 m), hard negatives
mined from a descriptor cache that is refreshed every N queries (Arandjelovic et al. 2016, Sec. 4)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class GPSMiner:
    """xb [N, 2] and xq [M, 2] metric positions (UTM metres)."""

    xb: np.ndarray
    xq: np.ndarray
    pos_radius_m: float = 10.0
    neg_radius_m: float = 25.0
    num_candidates: int = 1000
    num_hard: int = 10
    seed: int = 0
    exclude: np.ndarray | None = None  # per query, a database slot that is never its positive (itself), -1
    previous_hard: dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        tree = cKDTree(self.xb)
        ex = np.full(len(self.xq), -1) if self.exclude is None else self.exclude
        self.positives = [
            np.array(sorted(set(p) - {int(e)}), np.int64)
            for p, e in zip(tree.query_ball_point(self.xq, self.pos_radius_m), ex)
        ]
        self._not_negative = [set(p) for p in tree.query_ball_point(self.xq, self.neg_radius_m)]
        self.rng = np.random.default_rng(self.seed)

    def trainable(self) -> np.ndarray:
        """Queries with at least one potential positive and at least one definite negative."""
        n = len(self.xb)
        return np.array(
            [q for q in range(len(self.xq)) if len(self.positives[q]) and len(self._not_negative[q]) < n]
        )

    def negatives(self, q: int) -> np.ndarray:
        """All definite negatives of query q (database ids beyond neg_radius_m)."""
        mask = np.ones(len(self.xb), bool)
        mask[list(self._not_negative[q])] = False
        return np.nonzero(mask)[0]

    def best_positive(self, q: int, dq: np.ndarray, db_cache: np.ndarray) -> int:
        """The potential positive nearest in descriptor space (the latent best match)."""
        pos = self.positives[q]
        return int(pos[np.argmin(((db_cache[pos] - dq) ** 2).sum(1))])

    def hard_negatives(self, q: int, dq: np.ndarray, db_cache: np.ndarray) -> np.ndarray:
        """The num_hard negatives closest to the query among ~num_candidates sampled plus the previous hardest."""
        neg = self.negatives(q)
        cand = (
            neg
            if len(neg) <= self.num_candidates
            else self.rng.choice(neg, self.num_candidates, replace=False)
        )
        cand = np.unique(np.concatenate([cand, self.previous_hard.get(q, np.zeros(0, np.int64))]))
        d2 = ((db_cache[cand] - dq) ** 2).sum(1)
        hard = cand[np.argsort(d2, kind="stable")[: self.num_hard]]
        self.previous_hard[q] = hard
        return hard


def needs_refresh(step: int, every: int) -> bool:
    """The descriptor cache is recomputed before the first query and then every `every` queries."""
    return step % every == 0
