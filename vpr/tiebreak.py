"""The geometric tie-break: XFeat correspondences decide among the first candidates that the learned
descriptor cannot tell apart.

Neighbouring places of one street or corridor, and one place across day and night or seasons, get learned
similarities within a fraction of their spread; RootSIFT rarely verifies across those changes, XFeat
(Potje et al., CVPR 2024) does. Among the first `candidates` of the retrieval order, those whose learned
similarity is within `margin_sigma` standard deviations (of the similarities of the learned top 100) of
the top-1's are near-ties; the near-tie with the most evidence becomes the top-1 if it has at least
`min_inliers` and more than `ratio` times the top-1's.

The evidence (`evidence`) is, by default, `displacement`: of a pair's XFeat mutual matches, the most that
agree on one image displacement, within a box of side `window` times the XFeat images' longer side (the
weak geometric consistency of Jegou et al., ECCV 2008, on translation). It draws no sample, so a decision
is the same under any order of the matches or any seed; `ransac`, the rule before, counts MAGSAC
fundamental-matrix inliers (2 px) and asks a promotion to hold in `fits - 1` more fits of the two pairs
(RANSAC on the matches in other orders): 5 seeds still changed 134 of Nordland's 687 decisions that way,
the displacement changes none and loses no set's answer (README, "Retrieval methods"). A candidate the
learned descriptor clearly ranks lower is never promoted: XFeat also matches unrelated pairs of repeated
structure (README, "Quality")."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .features.evidence import evidence_count, mutual_matches, seeded_inliers, xfeat_inliers
from .options import default_conf
from .parallel import threads

SPREAD_DEPTH = 100  # the learned similarities whose spread scales the margin


def near_ties(sims: np.ndarray, sigma: float, margin_sigma: float) -> np.ndarray:
    """Indices of the candidates whose learned similarity is within margin_sigma * sigma of the first's."""
    return np.flatnonzero(sims[0] - sims <= margin_sigma * sigma)


def pick(inliers: np.ndarray, ties: np.ndarray, min_inliers: int, ratio: float = 1.0) -> int | None:
    """The near-tie to put first (an index into the candidates), or None: the order stands. It needs at
    least min_inliers and more than ratio times the top-1's."""
    best = int(ties[np.argmax(inliers[ties])])  # the first of equal maxima: the better-retrieved one
    if best == 0 or inliers[best] < min_inliers or inliers[best] <= ratio * inliers[0]:
        return None
    return best


def confirmed(
    refit: Callable[[int, int], int],
    best: int,
    fits: int,
    min_inliers: int,
    ratio: float = 1.0,
    seed: int = 0,
) -> bool:
    """Whether candidate best's promotion over the top-1 (candidate 0) holds in fits - 1 more fits:
    refit(candidate, seed) -> its inliers with RANSAC drawing in the order of that seed; seeds seed + 1 ..
    seed + fits - 1. It holds when best keeps at least min_inliers and more than ratio times the top-1's
    in each."""
    for k in range(1, fits):
        b = refit(best, seed + k)
        if b < min_inliers or b <= ratio * refit(0, seed + k):
            return False
    return True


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
    fits: int = default_conf["tiebreak"]["fits"],
    ratio: float = default_conf["tiebreak"]["ratio"],
    count: Callable | None = None,
) -> TieBreakResult:
    """Decide among positions (the first candidates, retrieval order) with their learned similarities sims
    (sigma: their spread); features(pos) -> (kpts, desc) of a database image; query() -> the query's
    (kpts, desc), asked for only when there are near-ties; known (database position -> inliers) lets
    several shortlists of one query share the matching, and receives what is matched here. Near-ties not
    matched within budget_ms (query extraction included) count 0 inliers; a promotion not confirmed by
    fits - 1 more fits within it does not happen. count(query, other) -> a pair's evidence (evidence_count);
    None: RANSAC inliers (xfeat_inliers), the only evidence that fits re-asks."""
    ties = near_ties(np.asarray(sims, float), sigma, margin_sigma)
    if len(ties) < 2:
        return TieBreakResult(None, {})
    t0 = time.perf_counter()
    q = query()
    known = {} if known is None else known

    def match(p: int) -> int | None:
        if (time.perf_counter() - t0) * 1e3 > budget_ms:
            return None  # out of time: this near-tie is not matched (and not remembered)
        return (count or xfeat_inliers)(q, features(p))

    todo = list(dict.fromkeys(int(positions[i]) for i in ties.tolist() if int(positions[i]) not in known))
    # side by side, one near-tie a core: MAGSAC is single-threaded and releases the GIL
    found = threads().map(match, todo) if len(todo) > 1 else map(match, todo)
    known.update((p, n) for p, n in zip(todo, found) if n is not None)
    inliers = np.zeros(len(positions), np.int64)
    for i in ties.tolist():
        inliers[i] = known.get(int(positions[i]), 0)
    seen = {int(positions[i]): int(inliers[i]) for i in ties.tolist() if int(positions[i]) in known}
    moved = pick(inliers, ties, min_inliers, ratio)
    if moved is not None and fits > 1 and count is None:
        pairs: dict[int, tuple] = {}  # candidate -> (its keypoints, the matches): matched once, refitted

        def refit(i: int, seed: int) -> int:
            if (time.perf_counter() - t0) * 1e3 > budget_ms:
                return 0  # out of time: the promotion is not confirmed
            if i not in pairs:
                kpts, desc = features(int(positions[i]))
                pairs[i] = (kpts, mutual_matches(q[1], desc))
            return seeded_inliers(q[0], *pairs[i], seed)

        moved = moved if confirmed(refit, moved, fits, min_inliers, ratio) else None
    return TieBreakResult(moved, seen)


def learned_spread(index, learned: np.ndarray) -> float:
    """The standard deviation of the query's SPREAD_DEPTH best learned similarities over the whole
    database (no geographic prior, whatever depth the shortlist used): the margin's unit."""
    return float(np.std(index.global_search("learned", learned, SPREAD_DEPTH, "ann")[0][:SPREAD_DEPTH]))


def head_similarities(index, qf, matches: list, conf: dict, spread: float | None) -> tuple:
    """(positions, learned similarities, their spread sigma) of the first `candidates` matches."""
    positions = np.array([m.pos for m in matches[: conf["candidates"]]], np.int64)
    sigma = learned_spread(index, qf.learned) if spread is None else spread
    return positions, index.vectors("learned", positions) @ qf.learned, sigma


def query_xfeat(index, qf, cache) -> tuple[np.ndarray, np.ndarray]:
    """The query's XFeat features: once per query (cache), from the work started ahead when there was
    some (start_query_xfeat), whose near-tie inliers then join the cache's. The work ahead stops after
    the near-tie it is matching: the tie-break matches the rest side by side, not one after the other."""
    if cache.query_xfeat is None:
        if cache.pending_xfeat is not None:
            finish_query_xfeat(cache)
        else:
            cache.query_xfeat = index.xfeat.extractor()(qf.image)
    return cache.query_xfeat


def start_query_xfeat(index, qf, matches: list, conf: dict, cache, spread: float | None) -> bool:
    """When the head of the retrieval order (before verification) has near-ties, start on another core
    what the tie-break will need: the query's XFeat features, then the near-ties' inliers, one after the
    other, beside RootSIFT verification instead of after it. Returns whether it started. The results wait
    in cache for the tie-break (query_xfeat); finish_query_xfeat stops and collects them when
    verification turns out decisive."""
    if cache.query_xfeat is not None or cache.pending_xfeat is not None or len(matches) < 2:
        return False
    positions, sims, sigma = head_similarities(index, qf, matches, conf, spread)
    ties = near_ties(np.asarray(sims, float), sigma, conf["margin_sigma"])
    if len(ties) < 2:
        return False
    todo = [int(p) for p in dict.fromkeys(positions[ties].tolist()) if int(p) not in cache.xfeat_inliers]
    stop = cache.stop_xfeat = threading.Event()
    extractor, features = index.xfeat.extractor(), index.xfeat_features
    count = evidence_count(conf, index.xfeat.options["long_side"]) or xfeat_inliers

    def ahead() -> tuple[tuple[np.ndarray, np.ndarray], dict[int, int]]:
        q, found = extractor(qf.image), {}
        for p in todo:
            if stop.is_set():
                break
            found[p] = count(q, features(p))
        return q, found

    cache.pending_xfeat = threads().submit(ahead)
    return True


def _collect(cache) -> None:
    q, found = cache.pending_xfeat.result()
    cache.pending_xfeat = None
    cache.query_xfeat = q
    for p, n in found.items():
        cache.xfeat_inliers.setdefault(p, n)


def finish_query_xfeat(cache) -> None:
    """Stop the work started ahead (it ends after the near-tie it is matching; no work of a query
    outlives it) and keep what it made."""
    if cache.pending_xfeat is not None:
        cache.stop_xfeat.set()
        _collect(cache)


def break_ties(
    index, qf, matches: list, conf: dict, cache, spread: float | None = None, budget_ms: float = float("inf")
) -> float:
    """Reorder matches (retrieval order, no decisive verification) in place by the tie-break; sets each
    matched candidate's `xfeat_inliers`. conf: the query's tie-break options (query.tiebreak). cache: the
    query's rerank.PairCache (its XFeat inliers and the query's XFeat features, extracted once, maybe
    started ahead); spread: the learned similarities' spread when the shortlist had it; budget_ms: what is
    left of the query's verification budget. Returns the milliseconds spent (query extraction included)."""
    t0 = time.perf_counter()
    head = matches[: conf["candidates"]]
    if len(head) < 2 or qf.learned is None or budget_ms <= 0:
        return 0.0
    positions, sims, sigma = head_similarities(index, qf, head, conf, spread)
    res = tie_break(
        lambda: query_xfeat(index, qf, cache),
        positions,
        sims,
        sigma,
        index.xfeat_features,
        conf["margin_sigma"],
        conf["min_inliers"],
        cache.xfeat_inliers,
        budget_ms - (time.perf_counter() - t0) * 1e3,
        conf["fits"],
        conf["ratio"],
        evidence_count(conf, index.xfeat.options["long_side"]),
    )
    for m in head:
        m.xfeat_inliers = res.inliers.get(m.pos)
    if res.moved is not None:
        matches.insert(0, matches.pop(res.moved))
    return (time.perf_counter() - t0) * 1e3
