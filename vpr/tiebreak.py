"""The geometric tie-break: XFeat correspondences decide among the first candidates that the learned
descriptor cannot tell apart.

Neighbouring places of one street or corridor, and one place across day and night or seasons, get learned
similarities within a fraction of their spread; RootSIFT rarely verifies across those changes, XFeat
(Potje et al., CVPR 2024) does. Among the first `candidates` of the retrieval order, those whose learned
similarity is within `margin_sigma` standard deviations (of the similarities of the learned top 100) of
the top-1's are near-ties; the near-tie with the most XFeat inliers (MNN matches, MAGSAC fundamental
matrix at 2 px in 640-px images) becomes the top-1 if it has at least `min_inliers` and more than the top-1 has. A
candidate the learned descriptor clearly ranks lower is never promoted: XFeat also fits tens of inliers
on unrelated pairs of repeated structure (README, "Quality")."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .features.xfeat import mutual_matches
from .options import default_conf
from .verify import ransac, verify_conf

SPREAD_DEPTH = 100  # the learned similarities whose spread scales the margin
RANSAC = verify_conf({"model": "fundamental", "threshold_px": 2.0})


def near_ties(sims: np.ndarray, sigma: float, margin_sigma: float) -> np.ndarray:
    """Indices of the candidates whose learned similarity is within margin_sigma * sigma of the first's."""
    return np.flatnonzero(sims[0] - sims <= margin_sigma * sigma)


def pick(inliers: np.ndarray, ties: np.ndarray, min_inliers: int) -> int | None:
    """The near-tie to put first (an index into the candidates), or None: the order stands."""
    best = int(ties[np.argmax(inliers[ties])])  # the first of equal maxima: the better-retrieved one
    if best == 0 or inliers[best] < min_inliers or inliers[best] <= inliers[0]:
        return None
    return best


@dataclass
class TieBreakResult:
    moved: int | None  # the candidate index that became the top-1, or None
    inliers: dict[int, int]  # database position -> XFeat inliers, for the candidates matched


def tie_break(
    query: Callable[[], tuple[np.ndarray, np.ndarray]],
    positions: np.ndarray,
    sims: np.ndarray,
    sigma: float,
    features,
    margin_sigma: float = default_conf["tiebreak"]["margin_sigma"],
    min_inliers: int = default_conf["tiebreak"]["min_inliers"],
    known: dict[int, int] | None = None,
    budget_ms: float = float("inf"),
) -> TieBreakResult:
    """Decide among positions (the first candidates, retrieval order) with their learned similarities sims
    (sigma: their spread); features(pos) -> (kpts, desc) of a database image; query() -> the query's
    (kpts, desc), asked for only when there are near-ties; known (database position -> inliers) lets
    several shortlists of one query share the matching, and receives what is matched here. Near-ties not
    matched within budget_ms (query extraction included) count 0 inliers."""
    ties = near_ties(np.asarray(sims, float), sigma, margin_sigma)
    if len(ties) < 2:
        return TieBreakResult(None, {})
    t0 = time.perf_counter()
    q = query()
    inliers = np.zeros(len(positions), np.int64)
    known = {} if known is None else known
    for i in ties.tolist():
        p = int(positions[i])
        if p not in known:
            if (time.perf_counter() - t0) * 1e3 > budget_ms:
                continue  # out of time: this near-tie is not matched (and not remembered)
            kpts, desc = features(p)
            known[p] = ransac(q[0], kpts, mutual_matches(q[1], desc), RANSAC).num_inliers
        inliers[i] = known[p]
    seen = {int(positions[i]): int(inliers[i]) for i in ties.tolist() if int(positions[i]) in known}
    return TieBreakResult(pick(inliers, ties, min_inliers), seen)


def learned_spread(index, learned: np.ndarray) -> float:
    """The standard deviation of the query's SPREAD_DEPTH best learned similarities over the whole
    database (no geographic prior, whatever depth the shortlist used): the margin's unit."""
    return float(np.std(index.global_search("learned", learned, SPREAD_DEPTH, "ann")[0][:SPREAD_DEPTH]))


def break_ties(
    index, qf, matches: list, conf: dict, cache, spread: float | None = None, budget_ms: float = float("inf")
) -> float:
    """Reorder matches (retrieval order, no decisive verification) in place by the tie-break; sets each
    matched candidate's `xfeat_inliers`. conf: the query's tie-break options (query.tiebreak). cache: the query's retrieval.PairCache (its XFeat inliers and
    the query's XFeat features, extracted once); spread: the learned similarities' spread when the
    shortlist had it; budget_ms: what is left of the query's verification budget. Returns the
    milliseconds spent (query extraction included)."""
    t0 = time.perf_counter()
    head = matches[: conf["candidates"]]
    if len(head) < 2 or qf.learned is None or budget_ms <= 0:
        return 0.0
    sigma = learned_spread(index, qf.learned) if spread is None else spread
    positions = np.array([m.pos for m in head], np.int64)
    sims = index.vectors("learned", positions) @ qf.learned

    def query() -> tuple[np.ndarray, np.ndarray]:
        if cache.query_xfeat is None:  # extracted once per query, and only when there are near-ties
            cache.query_xfeat = index.xfeat.extractor()(qf.image)
        return cache.query_xfeat

    res = tie_break(
        query,
        positions,
        sims,
        sigma,
        index.xfeat_features,
        conf["margin_sigma"],
        conf["min_inliers"],
        cache.xfeat_inliers,
        budget_ms - (time.perf_counter() - t0) * 1e3,
    )
    for m in head:
        m.xfeat_inliers = res.inliers.get(m.pos)
    if res.moved is not None:
        matches.insert(0, matches.pop(res.moved))
    return (time.perf_counter() - t0) * 1e3
