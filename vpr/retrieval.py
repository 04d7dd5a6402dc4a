"""The one query pipeline shared by the CLI, the evaluator and the service, as stages whose inputs and
outputs are in their signatures: decode (vpr.images) -> describe (vpr.index.describe) -> shortlist
(vpr.shortlist: BoVW / a kind's ANN / fused) -> re-rank (vpr.rerank: RANSAC, the decisive rule, the
XFeat tie-break) -> position estimate (vpr.rerank) -> pose (vpr.pose).

`Retriever` orchestrates them. It is stateless: it holds the index and its options only, so one is
shared by the service's threads; each stage returns what it made (features, a Shortlist, a Reranked
with its timings), and the evidence one query gathers about database images lives in that query's
PairCache."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import products
from .errors import ConfigError
from .images import DEFAULT_MAX_PIXELS, decode_image
from .index import Index
from .index.describe import QueryFeatures, describe
from .options import SHORTLIST, TOP_K, QueryOptions, resolve
from .pose import Pose, calibrated, intrinsics, localize
from .rerank import (
    Estimate,
    Match,
    PairCache,
    Reranked,
    estimate_position,
    matches_of,
    verified_matches,
    verify_candidates,
)
from .rerank import rerank as rerank_stage
from .runtime import check_deadline, query_scope
from .shortlist import Prior, Shortlist, method_name, why_empty
from .shortlist import shortlist as shortlist_stage
from .verify import Verification

__all__ = ["SHORTLIST", "TOP_K", "QueryResult", "Retriever"]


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


def without_inliers(matches: list[Match]) -> None:
    """Drop the verified correspondences from matches (an answer that did not ask for them)."""
    for m in matches:
        if m.verification is not None:
            m.verification.matches = m.verification.matches[:0]
            m.verification.inliers = m.verification.inliers[:0]


class Retriever:
    """Answers queries against one loaded index. options: overrides of the query options (vpr.options)
    over the index's recorded ones, for every query; each call may override them again. time_budget_ms:
    what a query's verification and tie-break may spend together."""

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

    @query_scope
    def shortlist(
        self,
        qf: QueryFeatures,
        method: str,
        k: int,
        stage: str = "ann",
        prior: Prior | None = None,
        options: QueryOptions | dict | None = None,
    ) -> Shortlist:
        """The k best database images by one retrieval method, best first (vpr.shortlist)."""
        return shortlist_stage(self.index, qf, method, k, stage, prior, self._opts(options))

    @query_scope
    def verify(
        self,
        qf: QueryFeatures,
        positions: np.ndarray,
        cache: PairCache | None = None,
        budget_ms=None,
        options: QueryOptions | dict | None = None,
    ) -> tuple[list[Verification | None], float]:
        """RANSAC of each candidate within the time budget, and what it cost (vpr.rerank.verify_candidates)."""
        budget = self.time_budget_ms if budget_ms is None else budget_ms
        return verify_candidates(self.index, qf, positions, self._opts(options).verification, budget, cache)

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
        """The shortlist verified and re-ranked (vpr.rerank.rerank); XFeat's tie-break only for the methods
        with the learned descriptor."""
        if not isinstance(shortlist, Shortlist):
            shortlist = Shortlist(*shortlist)
        ties = method_name(method) in ("learned", "fused")
        opts = self._opts(options)
        return rerank_stage(self.index, qf, shortlist, verify, opts, self.time_budget_ms, cache, ties)

    @query_scope
    def query(
        self,
        image: np.ndarray,
        method: str = "fused",
        top_k: int = TOP_K,
        shortlist: int = SHORTLIST,
        rerank: bool = True,
        stage: str = "ann",
        prior: Prior | None = None,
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
            found = self.shortlist(qf, method, max(shortlist, top_k) if rerank else top_k, stage, prior, opts)
            timings["shortlist"] = (time.perf_counter() - t0) * 1e3
            estimate, reason = None, None
            if len(found) == 0:
                matches, reason = [], why_empty(qf, method, prior)
            elif rerank:
                t0 = time.perf_counter()
                matches = self.rerank(qf, found, shortlist, method=method, options=opts).matches
                estimate, reason = estimate_position(matches, opts.min_inliers, opts.consistent_m)
                timings["rerank"] = (time.perf_counter() - t0) * 1e3
            else:
                matches, reason = matches_of(self.index, found.positions, found.scores), "re-ranking disabled"
            if estimate is None and len(matches) and not self.index.has_positions:
                reason = "the index has no positions (lat/lon): it answers similar images, never a position"
            found_pose, why = None, None
            if pose:
                check_deadline("the pose")
                t0 = time.perf_counter()
                positions = [m.pos for m in matches]
                known = verified_matches(matches, opts)
                found_pose, why = self.pose(qf, positions, image.shape[:2], exif, opts, known)
                timings["pose"] = (time.perf_counter() - t0) * 1e3
        if not return_inliers:
            without_inliers(matches)
        timings["total"] = sum(timings.values())
        return QueryResult(matches[:top_k], estimate, len(qf.kpts), timings, reason, qf.kpts, found_pose, why)

    @query_scope
    def pose(self, qf: QueryFeatures, positions, shape, exif=None, options=None, known=None):
        """(Pose or None, why there is none) of a query's camera against the database images at
        positions, best first (vpr.pose); shape (height, width) of the full image, exif the photo's bytes
        or path (its EXIF focal length); known: verification's matches per position (verified_matches)."""
        opts = self._opts(options)
        h, w = shape
        camera = calibrated(intrinsics(w, h, exif, float(opts.pose["focal_prior"])), self.index.scene)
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
