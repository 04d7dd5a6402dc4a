"""The one query pipeline shared by the CLI, the evaluator and the service:
decode -> extract -> encode -> shortlist (BoVW / VLAD ANN / fused) -> RANSAC re-rank -> position estimate.

Stateless: a Retriever holds the index and its options only, so one is shared by the service's threads;
each step returns what it made (features, a Shortlist, a Reranked with its timings), and the evidence
one query gathers about database images lives in that query's PairCache."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from . import kinds, products
from .errors import ConfigError
from .fusion import rrf
from .images import DEFAULT_MAX_PIXELS, decode_image
from .index import Index
from .index.describe import QueryFeatures, describe
from .options import QueryOptions, resolve
from .pose import Pose, intrinsics, localize
from .rerank import Estimate, Match, decisive_winner, estimate_position
from .runtime import check_deadline, query_scope, remaining_ms
from .tiebreak import SPREAD_DEPTH, break_ties, finish_query_xfeat, start_query_xfeat
from .verify import OnceWords, Verification, match_mnn_ratio_many, ransac, verify_pair

# bovw, every global descriptor kind (vpr.kinds: vlad, learned, ...) on its own, and their fusion
METHODS = ("bovw", *kinds.KINDS, "fused")
# older names a method is still accepted under (said once in --help): the learned descriptor was "netvlad"
METHOD_ALIASES = dict(kinds.KINDS.aliases)
TOP_K = 10  # matches answered by default
SHORTLIST = 50  # candidates verified by default
STAGES = ("exact", "ann")
# a query's descriptor product with all its candidates at most this large (entries) is made at once
SMALL_PRODUCT = 1_000_000
__all__ = [
    "PairCache",
    "QueryFeatures",
    "QueryResult",
    "Reranked",
    "Retriever",
    "Shortlist",
    "method_name",
    "supported_methods",
]


def _no_kind(kind: str, index) -> str:
    """Why a query of an index cannot use a descriptor kind, and what to do."""
    if kind == "learned":
        return "this index has no learned descriptors (it was built with --no-cnn); rebuild it without"
    return (
        f"this index has no {kind} descriptors (it holds {', '.join(index.kinds)}); "
        f"rebuild it with --kinds learned,{kind}"
    )


def verified_matches(matches: list[Match], options: QueryOptions) -> dict[int, np.ndarray] | None:
    """The tentative matches verification made per database position, when they are what a pose query
    would make itself (descriptor matching with the same ratio test); None otherwise (words mode)."""
    if options.verification.mode != "descriptors":
        return None
    return {m.pos: m.verification.matches for m in matches if m.verification is not None}


def supported_methods(index) -> tuple[str, ...]:
    """The methods an index answers: bovw, each kind it holds (a model kind needs its folder), fused."""
    return ("bovw", *index.kinds, "fused")


def method_name(method: str) -> str:
    """The method's current name (an alias such as netvlad -> learned); ConfigError for an unknown one."""
    method = METHOD_ALIASES.get(method, method)
    if method not in METHODS:
        valid = ",".join([*METHODS, *METHOD_ALIASES])
        raise ConfigError(f"unsupported method {method!r} not in {{{valid}}}")
    return method


@dataclass
class Shortlist:
    """The best database images of one retrieval method, best first: their scores and positions
    (`Index.ids_of` names them), and the spread (standard deviation) of the query's SPREAD_DEPTH best
    learned similarities over the whole database when the search already had them (None: the tie-break
    computes it). Unpacks as (scores, positions)."""

    scores: np.ndarray
    positions: np.ndarray
    learned_spread: float | None = None

    def __iter__(self):
        yield from (self.scores, self.positions)

    def __len__(self) -> int:
        return len(self.positions)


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


@dataclass
class QueryResult:
    matches: list[Match]
    estimate: Estimate | None
    num_keypoints: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    abstain_reason: str | None = None
    query_kpts: np.ndarray | None = None  # [N, 4], what the inlier correspondences index into
    pose: Pose | None = None  # the camera pose, when asked for (vpr.pose)
    pose_reason: str | None = None  # why a pose asked for is missing (None when none was asked for)


class Retriever:
    """Answers queries against one loaded index. options: overrides of the query options (vpr.options)
    over the index's recorded ones, for every query; each call may override them again."""

    def __init__(self, index: Index, options: dict | None = None, time_budget_ms: float = 5000.0):
        products.kernel()  # checked and chosen now (logged), not inside the first query's budget
        self.index = index
        facts = (index.books.bovw.size, index.local.desc is not None)
        self.options: QueryOptions = resolve(index.conf["query"], options, index_facts=facts)
        self.time_budget_ms = time_budget_ms

    @property
    def verify_conf(self):
        """The verification options of this retriever's queries (vpr.verify)."""
        return self.options.verification

    def _opts(self, options: QueryOptions | dict | None) -> QueryOptions:
        if isinstance(options, QueryOptions):
            return options
        return self.options.with_overrides(options)

    @query_scope
    def encode(self, img: np.ndarray) -> tuple[QueryFeatures, dict[str, float]]:
        """Query features of an image (BGR [H, W, 3] or grayscale [H, W]), with per-step timings."""
        return describe(self.index, img)

    @query_scope
    def describe(self, image: np.ndarray, kind: str) -> tuple[np.ndarray, dict[str, float]]:
        """(global descriptor of a kind, timings) of an image: a model kind needs no local features."""
        kind = method_name(kind)
        if kind in self.index.encoders:
            t0 = time.perf_counter()
            v = self.index.encoders[kind]([image])[0]
            return v, {kind: (time.perf_counter() - t0) * 1e3}
        qf, timings = self.encode(image)
        return qf.vector(kind), timings

    def _global(self, kind: str, qf: QueryFeatures, k: int, stage: str, prior) -> Shortlist:
        v = qf.vector(kind)
        if v is None:
            raise ConfigError(_no_kind(kind, self.index))
        if kind == "vlad" and len(qf.kpts) == 0:
            return Shortlist(np.zeros(0, np.float32), np.zeros(0, np.int64))
        scores, pos = self.index.global_search(kind, v, k, stage, prior)
        spread = None
        if kind == "learned" and prior is None and (k >= SPREAD_DEPTH or len(scores) >= len(self.index)):
            spread = float(np.std(scores[:SPREAD_DEPTH]))  # over the whole database, as the tie-break needs
        return Shortlist(scores, pos, spread)

    @query_scope
    def shortlist(
        self,
        qf: QueryFeatures,
        method: str,
        k: int,
        stage: str = "ann",
        prior: tuple[float, float, float] | None = None,
        options: QueryOptions | dict | None = None,
    ) -> Shortlist:
        """The k best database images by one retrieval method, best first. `fused` fuses every stream at
        the fusion depth whatever k, so its order never depends on how deep the shortlist goes: a k beyond
        what the fusion ranks is filled from the leading stream's deeper candidates, after the fused ones."""
        method = method_name(method)
        if stage not in STAGES:
            raise ConfigError(f"unsupported stage {stage!r} not in {{{','.join(STAGES)}}}")
        if method not in ("bovw", "fused"):
            return self._global(method, qf, k, stage, prior)
        opts = self._opts(options)
        if method == "bovw":
            return Shortlist(*self.index.bovw_search(qf.words, k, prior, opts.bovw_max_postings))
        # fused: BoVW and every kind of the index (VLAD, its model kinds), each fusion.depth deep
        fusion = opts.fusion
        depth = int(fusion["depth"])
        streams = {"bovw": self.index.bovw_search(qf.words, depth, prior, opts.bovw_max_postings)[1]}
        spread = None
        models = list(qf.descriptors)  # the index's model kinds, in vpr.kinds' order (describe)
        for kind in ("vlad", *models):
            found = self._global(kind, qf, depth, stage, prior)
            streams[kind] = found.positions
            spread = found.learned_spread if kind == "learned" else spread
        weighted = bool(models)  # without a model kind: plain RRF, BoVW and VLAD equal
        weights = [fusion["weights"][m] for m in streams] if weighted else None
        s, pos = rrf(list(streams.values()), fusion["k"] if weighted else fusion["plain_k"], weights)
        if k > len(pos):  # deeper than the fusion ranks: the leading stream's next candidates, after them
            lead = models[0] if weighted else "vlad"
            deeper = self._global(lead, qf, k, stage, prior).positions
            extra = deeper[~np.isin(deeper, pos)][: k - len(pos)]
            floor = float(s[-1]) if len(s) else 0.0
            s = np.concatenate([s, np.linspace(floor, 0.0, len(extra) + 1, dtype=np.float32)[1:]])
            pos = np.concatenate([pos, extra])
        return Shortlist(s[:k], pos[:k], spread)

    @query_scope
    def verify(
        self,
        qf: QueryFeatures,
        positions: np.ndarray,
        cache: PairCache | None = None,
        budget_ms=None,
        options: QueryOptions | dict | None = None,
    ) -> tuple[list[Verification | None], float]:
        """(RANSAC of each candidate until the time budget runs out, None = not verified in time; the
        milliseconds the verifications cost, cached ones at what they cost when made). cache lets several
        shortlists of one query share the work (under one set of verification options)."""
        vc = self._opts(options).verification
        out: list[Verification | None] = []
        spent = 0.0
        budget = min(self.time_budget_ms if budget_ms is None else budget_ms, remaining_ms())
        t0 = time.perf_counter()
        desc_q = qf.desc if vc.mode == "descriptors" else None  # as stored: the 8-bit products
        words_q = OnceWords.of(qf.words) if vc.mode == "words" else qf.words  # one side, sorted once
        done = cache.verifications if cache is not None else {}
        # each candidate's features read once (views of the memory-mapped arrays); small descriptor sets
        # (a few dozen keypoints an image) are matched all in one product
        feats = {i: self.index.features(i) for i in positions.tolist() if i not in done}
        ahead, ahead_ms = self._match_small(desc_q, {i: f[2] for i, f in feats.items()}, vc)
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

    @staticmethod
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

    @query_scope
    def rerank(
        self,
        qf: QueryFeatures,
        shortlist: Shortlist,
        verify: int,
        cache: PairCache | None = None,
        method: str = "fused",
        options: QueryOptions | dict | None = None,
    ) -> Reranked:
        """The shortlist as matches in retrieval order, the first `verify` with their verification; the
        best verified one moves to the top only when its evidence is decisive (see decisive_winner).
        Otherwise, for the methods with the learned descriptor, XFeat may break its near-ties at the top
        (vpr.tiebreak), within what is left of the time budget."""
        if not isinstance(shortlist, Shortlist):
            shortlist = Shortlist(*shortlist)
        opts = self._opts(options)
        cache = cache if cache is not None else PairCache()
        matches = self._matches(shortlist.positions, shortlist.scores)
        ties = (
            self.index.xfeat is not None
            and opts.tiebreak["enabled"]
            and qf.learned is not None
            and method_name(method) in ("learned", "fused")
        )
        t0 = time.perf_counter()
        if ties and opts.tiebreak["overlap"]:
            start_query_xfeat(self.index, qf, matches, opts.tiebreak, cache, shortlist.learned_spread)
        ahead_ms = (time.perf_counter() - t0) * 1e3
        try:
            verifications, verify_ms = self.verify(qf, shortlist.positions[:verify], cache, options=opts)
            for m, v in zip(matches, verifications):
                m.verification, m.inliers = v, (None if v is None else v.num_inliers)
            latlon = np.array([[np.nan, np.nan] if m.lat is None else [m.lat, m.lon] for m in matches], float)
            inliers = [m.inliers or 0 for m in matches]
            win = decisive_winner(inliers, opts.min_inliers, opts.decisive_ratio, latlon, opts.consistent_m)
            out = Reranked(matches, verify_ms)
            t0 = time.perf_counter()
            if win is not None:
                matches.insert(0, matches.pop(win))
            elif ties:
                left = max(0.0, min(self.time_budget_ms - verify_ms, remaining_ms()))
                break_ties(self.index, qf, matches, opts.tiebreak, cache, shortlist.learned_spread, left)
        finally:
            finish_query_xfeat(cache)  # work started ahead ends with the query, needed or not (or failed)
        if ties:
            out.tiebreak_ms = ahead_ms + (time.perf_counter() - t0) * 1e3
        return out

    @query_scope
    def query(
        self,
        image: np.ndarray,
        method: str = "fused",
        top_k: int = TOP_K,
        shortlist: int = SHORTLIST,
        rerank: bool = True,
        stage: str = "ann",
        prior: tuple[float, float, float] | None = None,
        return_inliers: bool = False,
        options: QueryOptions | dict | None = None,
        pose: bool = False,
        exif: bytes | None = None,
    ) -> QueryResult:
        """The full pipeline for one image (BGR or grayscale); options: this query's overrides of the
        retriever's query options (vpr.options); pose: the camera pose too (a model-backed index), its
        focal length from exif (the photo file's bytes) when they have one."""
        if top_k < 1 or shortlist < 1:
            raise ConfigError("top_k and shortlist must be >= 1")
        method, opts = method_name(method), self._opts(options)
        qf, timings = self.encode(image)
        with self.index.lock.read():  # the shortlist to the pose see one state of the index
            check_deadline("the shortlist")
            t0 = time.perf_counter()
            depth = max(shortlist, top_k) if rerank else top_k
            found = self.shortlist(qf, method, depth, stage, prior, opts)
            timings["shortlist"] = (time.perf_counter() - t0) * 1e3
            estimate, reason = None, None
            if len(found) == 0:
                matches, reason = [], self._why_empty(qf, method, prior)
            elif rerank:
                t0 = time.perf_counter()
                matches = self.rerank(qf, found, shortlist, method=method, options=opts).matches
                estimate, reason = estimate_position(matches, opts.min_inliers, opts.consistent_m)
                timings["rerank"] = (time.perf_counter() - t0) * 1e3
            else:
                matches, reason = self._matches(found.positions, found.scores), "re-ranking disabled"
            if estimate is None and len(matches) and not self.index.has_positions:
                reason = "the index has no positions (lat/lon): it answers similar images, never a position"
            found_pose, why = None, None
            if pose:
                check_deadline("the pose")
                t0 = time.perf_counter()
                positions = [m.pos for m in matches]
                found_pose, why = self.pose(
                    qf, positions, image.shape[:2], exif, opts, verified_matches(matches, opts)
                )
                timings["pose"] = (time.perf_counter() - t0) * 1e3
        if not return_inliers:
            for m in matches:
                if m.verification is not None:
                    m.verification.matches = m.verification.matches[:0]
                    m.verification.inliers = m.verification.inliers[:0]
        timings["total"] = sum(timings.values())
        return QueryResult(matches[:top_k], estimate, len(qf.kpts), timings, reason, qf.kpts, found_pose, why)

    @query_scope
    def pose(self, qf: QueryFeatures, positions, shape, exif=None, options=None, known=None):
        """(Pose or None, why there is none) of a query's camera against the database images at
        positions, best first (vpr.pose); shape (height, width) of the full image, exif the photo's bytes
        or path (its EXIF focal length); known: verification's matches per position (verified_matches)."""
        opts = self._opts(options)
        h, w = shape
        camera = intrinsics(w, h, exif, float(opts.pose["focal_prior"]))
        ratio = opts.verification.ratio
        return localize(self.index, qf.kpts, qf.desc, positions, camera, opts.pose, ratio, known)

    @staticmethod
    def decode(data: bytes, source: str, max_pixels: int = DEFAULT_MAX_PIXELS, allowed=None):
        """(image, decode ms) of uploaded bytes under the limits (ImageError otherwise)."""
        t0 = time.perf_counter()
        image = decode_image(data, source, max_pixels, allowed)
        return image, (time.perf_counter() - t0) * 1e3

    @query_scope
    def query_bytes(
        self,
        data: bytes,
        source: str = "upload",
        max_pixels: int = DEFAULT_MAX_PIXELS,
        allowed: tuple[str, ...] | None = None,
        **kw,
    ) -> QueryResult:
        image, decode_ms = self.decode(data, source, max_pixels, allowed)
        check_deadline("feature extraction")
        if kw.get("pose"):
            kw.setdefault("exif", data)
        res = self.query(image, **kw)
        res.timings_ms = {"decode": decode_ms, **res.timings_ms}
        res.timings_ms["total"] += decode_ms
        return res

    def _why_empty(self, qf: QueryFeatures, method: str, prior) -> str:
        """Why a shortlist came back empty, in the words a user can act on."""
        if prior is not None:
            lat, lon, radius = prior
            return f"no database image within {radius:g} m of the prior ({lat:.6f}, {lon:.6f})"
        if len(qf.kpts) == 0 and (not qf.descriptors or method in ("bovw", "vlad")):
            return f"the query has no local features, which method {method} needs"
        return (
            "no database image shares a visual word with the query"
            if method == "bovw"
            else "the index is empty"
        )

    def _matches(self, positions: np.ndarray, scores: np.ndarray) -> list[Match]:
        rows = self.index.rows(positions.tolist())
        return [
            Match(r["id"], r["name"], r["lat"], r["lon"], float(s), pos=p)
            for r, s, p in zip(rows, scores.tolist(), positions.tolist())
        ]
