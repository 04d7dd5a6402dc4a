"""The re-ranking stage: a shortlist's candidates verified by RANSAC within a time budget, the
decisive-winner rule that lets a verified candidate move to the top, the XFeat tie-break otherwise
(vpr.tiebreak), and the position estimate from the verified matches (or why there is none)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from . import geo
from .calibrate import Tail
from .errors import ConfigError
from .index import Index
from .index.describe import QueryFeatures
from .options import QueryOptions, default_conf
from .runtime import remaining_ms
from .shortlist import Shortlist
from .tiebreak import break_ties, finish_query_xfeat, start_query_xfeat
from .verify import OnceWords, Verification, match_mnn_ratio_many, ransac, verify_pair

# the defaults of query.decisive_ratio and query.consistent_m (vpr.options), for callers without options
DECISIVE_RATIO, CONSISTENT_M = default_conf["decisive_ratio"], default_conf["consistent_m"]
# a query's descriptor product with all its candidates at most this large (entries) is made at once
SMALL_PRODUCT = 1_000_000


@dataclass
class Match:
    id: int
    name: str
    lat: float | None
    lon: float | None
    score: float
    inliers: int | None = None
    verification: Verification | None = None
    xfeat_inliers: int | None = None  # the tie-break's evidence, for the candidates it matched
    pos: int = -1  # position in the index arrays (the image is named by id; pos is internal)


@dataclass
class Estimate:
    lat: float
    lon: float
    uncertainty_m: float
    confidence: float
    support: int  # number of verified database images behind it


def decisive_winner(
    inliers: list[int],
    min_inliers: int,
    ratio: float = DECISIVE_RATIO,
    latlon: np.ndarray | None = None,
    consistent_m: float = CONSISTENT_M,
) -> int | None:
    """Index of the candidate with the most inliers if they are decisive: >= min_inliers, >= ratio times and
    more than those of every rival, or None (weak or contested geometry never reorders a shortlist). Rivals are the
    other candidates, except those within consistent_m of it when latlon [N, 2] (NaN: unknown) says so:
    neighbouring views of one place support it rather than contest it."""
    if not len(inliers):
        return None
    n = np.asarray(inliers, float)
    best = int(np.argmax(n))  # the first of equal maxima: the better-retrieved one
    rival = np.arange(len(n)) != best
    if latlon is not None and np.isfinite(latlon[best]).all():
        with np.errstate(invalid="ignore"):
            near = (
                geo.haversine_m(latlon[best, 0], latlon[best, 1], latlon[:, 0], latlon[:, 1]) <= consistent_m
            )
        rival &= ~near
    rest = float(n[rival].max()) if rival.any() else 0.0
    return best if n[best] >= max(min_inliers, ratio * rest) and n[best] > rest else None


def estimate_position(
    matches: list[Match], min_inliers: int, consistent_m: float = CONSISTENT_M
) -> tuple[Estimate | None, str | None]:
    """Inlier-weighted position of the verified matches within consistent_m of the answer's place, so the
    estimate and the top match tell one story: the place is the top match's when it is verified, else
    the best verified match within consistent_m of it; when no verified match is near the top one the
    answer abstains and says why. Positions are averaged on the sphere (geo.mean_latlon)."""
    strong = [m for m in matches if m.inliers is not None and m.inliers >= min_inliers]
    verified = [m for m in strong if m.lat is not None]
    if not verified:
        if strong:  # the geometry is fine: what is missing is where those images were taken
            return None, f"{len(strong)} candidates verified, but none has a position (lat/lon) in the index"
        return None, f"no candidate verified with >= {min_inliers} inliers"
    top = matches[0]
    if any(m is top for m in verified):
        best = top
    else:
        near = (
            []
            if top.lat is None
            else [m for m in verified if geo.haversine_m(top.lat, top.lon, m.lat, m.lon) <= consistent_m]
        )
        if not near:
            return None, (
                f"the top match (id {top.id}) is not verified with >= {min_inliers} inliers and none of the "
                f"{len(verified)} verified candidates is within {consistent_m:g} m of it"
            )
        best = max(near, key=lambda m: m.inliers)
    lat = np.array([m.lat for m in verified])
    lon = np.array([m.lon for m in verified])
    w = np.array([m.inliers for m in verified], float)
    d_best = geo.haversine_m(best.lat, best.lon, lat, lon)
    agree = d_best <= consistent_m
    rival = float(w[~agree].max()) if (~agree).any() else 0.0
    wa = w[agree]
    est_lat, est_lon = geo.mean_latlon(lat[agree], lon[agree], wa)
    spread = geo.haversine_m(est_lat, est_lon, lat[agree], lon[agree])
    uncertainty = float(max(np.sqrt((wa * spread**2).sum() / wa.sum()), 5.0) + 5.0)
    confidence = float(best.inliers / (best.inliers + rival + min_inliers))
    return Estimate(est_lat, est_lon, uncertainty, confidence, int(agree.sum())), None


@dataclass
class PairCache:
    """What one query has learnt about database images, one map per kind of evidence, so that several
    shortlists of the query (the evaluator's methods) verify each pair once: RANSAC verifications with
    their milliseconds, XFeat inlier counts, and the query's own XFeat features (extracted once; pending
    while the tie-break's work started beside verification runs, stop_xfeat stopping it)."""

    verifications: dict[int, tuple[Verification | None, float]] = field(default_factory=dict)
    xfeat_inliers: dict[int, int] = field(default_factory=dict)
    query_xfeat: tuple[np.ndarray, np.ndarray] | None = None
    pending_xfeat: Future | None = None
    stop_xfeat: threading.Event | None = None


@dataclass
class Reranked:
    """Re-ranked matches (decisive verification, else the tie-break) and what each step cost (ms)."""

    matches: list[Match]
    verify_ms: float = 0.0
    tiebreak_ms: float = 0.0

    @property
    def ms(self) -> float:
        return self.verify_ms + self.tiebreak_ms


def matches_of(index: Index, positions: np.ndarray, scores: np.ndarray) -> list[Match]:
    """A shortlist's candidates as matches (id, name, position), in its order, not yet verified."""
    rows = index.rows(positions.tolist())
    return [
        Match(r["id"], r["name"], r["lat"], r["lon"], float(s), pos=p)
        for r, s, p in zip(rows, scores.tolist(), positions.tolist())
    ]


def verified_matches(matches: list[Match], options: QueryOptions) -> dict[int, np.ndarray] | None:
    """The tentative matches verification made per database position, when they are what a pose query
    would make itself (descriptor matching with the same ratio test); None otherwise (words mode)."""
    if options.verification.mode != "descriptors":
        return None
    return {m.pos: m.verification.matches for m in matches if m.verification is not None}


def verify_candidates(
    index: Index,
    qf: QueryFeatures,
    positions: np.ndarray,
    vc: SimpleNamespace,
    budget_ms: float,
    cache: PairCache | None = None,
) -> tuple[list[Verification | None], float]:
    """(RANSAC of each candidate until the time budget (or the query's deadline) runs out, None = not
    verified in time; the milliseconds the verifications cost, cached ones at what they cost when made).
    cache lets several shortlists of one query share the work (under one set of verification options)."""
    out: list[Verification | None] = []
    spent = 0.0
    budget = min(budget_ms, remaining_ms())
    t0 = time.perf_counter()
    desc_q = qf.desc if vc.mode == "descriptors" else None  # as stored: the 8-bit products
    words_q = OnceWords.of(qf.words) if vc.mode == "words" else qf.words  # one side, sorted once
    done = cache.verifications if cache is not None else {}
    # each candidate's features read once (views of the memory-mapped arrays); small descriptor sets
    # (a few dozen keypoints an image) are matched all in one product
    feats = {i: index.features(i) for i in positions.tolist() if i not in done}
    ahead, ahead_ms = _match_small(desc_q, {i: f[2] for i, f in feats.items()}, vc)
    for i in positions.tolist():
        if i in done:
            out.append(done[i][0])
            spent += done[i][1]
            continue
        if (time.perf_counter() - t0) * 1e3 > budget:
            out.append(None)
            continue
        t_pair = time.perf_counter()
        kpts, words, desc = feats[i]
        if vc.mode == "descriptors" and desc is None:
            raise ConfigError("this index stores no descriptors; use verification mode 'words'")
        if i in ahead:
            v = ransac(qf.kpts, kpts, ahead[i], vc)
        else:
            v = verify_pair(
                qf.kpts, kpts, vc, desc_q, None if desc is None else np.asarray(desc), words_q, words
            )
        out.append(v)
        pair_ms = (time.perf_counter() - t_pair) * 1e3 + (ahead_ms if i in ahead else 0.0)
        spent += pair_ms
        done[i] = (v, pair_ms)
    return out, spent


def _match_small(desc_q, descs: dict[int, np.ndarray | None], vc) -> tuple[dict[int, np.ndarray], float]:
    """(position -> descriptor matches, the milliseconds a pair they cost) of the candidates' descs
    (position -> descriptors), made in one product when the query's and theirs are few enough
    (SMALL_PRODUCT entries in all); nothing otherwise, and each pair is matched on its own (verify_pair)."""
    if desc_q is None or len(descs) < 2 or any(d is None for d in descs.values()):
        return {}, 0.0
    if len(desc_q) * sum(len(d) for d in descs.values()) > SMALL_PRODUCT:
        return {}, 0.0
    t0 = time.perf_counter()
    found = match_mnn_ratio_many(desc_q, list(descs.values()), vc.ratio)
    return dict(zip(descs, found)), (time.perf_counter() - t0) * 1e3 / len(descs)


def significant(index: Index, opts: QueryOptions, verified: int) -> tuple[int, dict]:
    """(the inliers a verified candidate needs to move up, the tie-break's options): the constants, raised
    to the index's calibrated gates (vpr.calibrate) at the query's tests (the candidates verified, the
    tie-break's near-ties) when the index has a calibration and query.significance is enabled. The
    XFeat gate holds only for the evidence it was measured with (the displacement, in its window)."""
    cal = getattr(index, "calibration", None)
    tiebreak = opts.tiebreak
    if not cal or not opts.significance["enabled"]:
        return opts.min_inliers, tiebreak
    fa = float(opts.significance["false_alarms"])
    gate = Tail.of(cal["verification"]).gate(max(verified, 1), fa)
    min_inliers = max(opts.min_inliers, int(np.ceil(gate)))
    xfeat = Tail.of(cal.get("xfeat"))
    same = tiebreak["evidence"] == "displacement" and tiebreak["window"] == cal.get("xfeat_window")
    if xfeat is not None and same and opts.significance["tiebreak"]:
        need = int(np.ceil(xfeat.gate(tiebreak["candidates"], fa)))
        tiebreak = {**tiebreak, "min_inliers": max(tiebreak["min_inliers"], need)}
    return min_inliers, tiebreak


def rerank(
    index: Index,
    qf: QueryFeatures,
    shortlist: Shortlist,
    verify: int,
    opts: QueryOptions,
    budget_ms: float,
    cache: PairCache | None = None,
    ties: bool = True,
) -> Reranked:
    """The shortlist as matches in retrieval order, the first `verify` with their verification; the
    best verified one moves to the top only when its evidence is decisive (decisive_winner). Otherwise,
    when ties (the method has the learned descriptor) and the index and options allow it, XFeat may
    break the near-ties at the top (vpr.tiebreak), within what is left of budget_ms."""
    cache = cache if cache is not None else PairCache()
    matches = matches_of(index, shortlist.positions, shortlist.scores)
    ties = ties and index.xfeat is not None and opts.tiebreak["enabled"] and qf.learned is not None
    min_inliers, tiebreak = significant(index, opts, min(verify, len(matches)))
    t0 = time.perf_counter()
    if ties and tiebreak["overlap"]:
        start_query_xfeat(index, qf, matches, tiebreak, cache, shortlist.learned_spread)
    ahead_ms = (time.perf_counter() - t0) * 1e3
    try:
        found, verify_ms = verify_candidates(
            index, qf, shortlist.positions[:verify], opts.verification, budget_ms, cache
        )
        for m, v in zip(matches, found):
            m.verification, m.inliers = v, (None if v is None else v.num_inliers)
        latlon = np.array([[np.nan, np.nan] if m.lat is None else [m.lat, m.lon] for m in matches], float)
        inliers = [m.inliers or 0 for m in matches]
        win = decisive_winner(inliers, min_inliers, opts.decisive_ratio, latlon, opts.consistent_m)
        out = Reranked(matches, verify_ms)
        t0 = time.perf_counter()
        if win is not None:
            matches.insert(0, matches.pop(win))
        elif ties:
            left = max(0.0, min(budget_ms - verify_ms, remaining_ms()))
            break_ties(index, qf, matches, tiebreak, cache, shortlist.learned_spread, left)
    finally:
        finish_query_xfeat(cache)  # work started ahead ends with the query, needed or not (or failed)
    if ties:
        out.tiebreak_ms = ahead_ms + (time.perf_counter() - t0) * 1e3
    return out
