"""The one query pipeline shared by the CLI, the evaluator and the service:
decode -> extract -> encode -> shortlist (BoVW / VLAD ANN / fused) -> RANSAC re-rank -> position estimate."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .datasets.exif import gps_from_bytes
from .errors import ConfigError, ImageError
from .fusion import FUSE_DEPTH, FUSION_K, FUSION_WEIGHTS, RRF_K, rrf
from .images import DEFAULT_MAX_PIXELS, decode_image, sniff_format
from .index import Index
from .index.encode import encode, extract
from .index.live import addition_row
from .rerank import Estimate, Match, decisive_winner, estimate_position
from .tiebreak import break_ties
from .verify import Verification, resolve_mode, verify_conf, verify_pair

METHODS = ("bovw", "vlad", "netvlad", "fused")
TOP_K = 10  # matches answered by default
SHORTLIST = 50  # candidates verified by default
STORED_EXTENSIONS = {"jpeg": "jpg", "png": "png", "webp": "webp"}  # of the bytes an addition keeps
STAGES = ("exact", "ann")


@dataclass
class QueryFeatures:
    kpts: np.ndarray
    desc: np.ndarray
    words: np.ndarray
    vlad: np.ndarray  # PCA-whitened [dim]
    netvlad: np.ndarray | None = None  # [dim'] when the index has NetVLAD descriptors
    image: np.ndarray | None = None  # the decoded query, for the tie-break's XFeat (extracted on demand)
    xfeat: tuple[np.ndarray, np.ndarray] | None = None
    learned_scores: np.ndarray | None = None  # the learned stream's best similarities, best first


@dataclass
class QueryResult:
    matches: list[Match]
    estimate: Estimate | None
    num_keypoints: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    abstain_reason: str | None = None
    query_kpts: np.ndarray | None = None  # [N, 4], what the inlier correspondences index into


class Retriever:
    """Answers queries against one loaded index."""

    def __init__(self, index: Index, verify: dict | None = None, time_budget_ms: float = 5000.0):
        self.index = index
        self.verify_conf = verify_conf(verify)
        self.verify_conf.mode = resolve_mode(
            self.verify_conf.mode, index.books.bovw.size, index.local.desc is not None
        )
        self.time_budget_ms = time_budget_ms
        self.last_verify_ms = self.last_tiebreak_ms = 0.0

    def encode(self, gray: np.ndarray) -> tuple[QueryFeatures, dict[str, float]]:
        """Query features of an image (BGR [H, W, 3] or grayscale [H, W]; local features see grey, the
        learned descriptor colour), with per-step timings."""
        t0 = time.perf_counter()
        kpts, desc = extract(self.index.extractor, gray)
        t1 = time.perf_counter()
        e = encode(kpts, desc, self.index.books)
        v = self.index.books.pca(e.vlad) if len(kpts) else np.zeros(self.index.books.pca.dim, np.float32)
        t2 = time.perf_counter()
        timings = {"extract": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3}
        nv = None
        if self.index.netvlad is not None:  # the CNN does not need keypoints: a blank wall still gets one
            nv = self.index.netvlad([gray])[0]
            timings["netvlad"] = (time.perf_counter() - t2) * 1e3
        return QueryFeatures(kpts, desc, e.words, v, nv, gray), timings

    def describe(self, gray: np.ndarray, kind: str) -> tuple[np.ndarray, dict[str, float]]:
        """(global descriptor of a kind, timings) of an image: the learned one needs no local features."""
        if kind == "netvlad" and self.index.netvlad is not None:
            t0 = time.perf_counter()
            v = self.index.netvlad([gray])[0]
            return v, {"netvlad": (time.perf_counter() - t0) * 1e3}
        qf, timings = self.encode(gray)
        return (qf.netvlad if kind == "netvlad" else qf.vlad), timings

    def _global(self, kind: str, qf: QueryFeatures, k: int, stage: str, prior):
        if kind == "netvlad" and qf.netvlad is None:
            raise ConfigError(
                "this index has no NetVLAD descriptors; build it with `vpr index --netvlad MODEL`"
            )
        if kind == "vlad" and len(qf.kpts) == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        scores, pos = self.index.global_search(
            kind, qf.vlad if kind == "vlad" else qf.netvlad, k, stage, prior
        )
        if kind == "netvlad":
            qf.learned_scores = scores  # their spread scales the tie-break's margin
        return scores, pos

    def shortlist(
        self,
        qf: QueryFeatures,
        method: str,
        k: int,
        stage: str = "ann",
        prior: tuple[float, float, float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(scores, pos) of the k best database images by one retrieval method, best first (positions;
        `Index.ids_of` names them)."""
        if method not in METHODS:
            raise ConfigError(f"unsupported method {method!r} not in {{{','.join(METHODS)}}}")
        if stage not in STAGES:
            raise ConfigError(f"unsupported stage {stage!r} not in {{{','.join(STAGES)}}}")
        if method in ("vlad", "netvlad"):
            return self._global(method, qf, k, stage, prior)
        if method == "bovw":
            return self.index.bovw_search(qf.words, k, prior)
        # fused: BoVW + VLAD, + the learned descriptor when the index has it, each FUSE_DEPTH deep
        depth = max(k, FUSE_DEPTH)
        streams = {
            "bovw": self.index.bovw_search(qf.words, depth, prior)[1],
            "vlad": self._global("vlad", qf, depth, stage, prior)[1],
        }
        if qf.netvlad is not None:
            streams["netvlad"] = self._global("netvlad", qf, depth, stage, prior)[1]
        weighted = "netvlad" in streams  # without the learned stream: plain RRF, as before
        weights = [FUSION_WEIGHTS[m] for m in streams] if weighted else None
        s, pos = rrf(list(streams.values()), FUSION_K if weighted else RRF_K, weights)
        return s[:k], pos[:k]

    def verify(
        self, qf: QueryFeatures, positions: np.ndarray, cache: dict | None = None
    ) -> list[Verification | None]:
        """RANSAC for each candidate until the time budget runs out (None = not verified in time).

        cache (database position -> Verification) lets several shortlists of one query share the work."""
        out: list[Verification | None] = []
        t0 = time.perf_counter()
        self.last_verify_ms = self.last_tiebreak_ms = 0.0  # with cached verifications: honest latencies
        desc_q = qf.desc.astype(np.float32) if self.verify_conf.mode == "descriptors" else None
        for i in positions.tolist():
            if cache is not None and i in cache:
                out.append(cache[i][0])
                self.last_verify_ms += cache[i][1]
                continue
            if (time.perf_counter() - t0) * 1e3 > self.time_budget_ms:
                out.append(None)
                continue
            t_pair = time.perf_counter()
            kpts, words, desc = self.index.features(i)
            if self.verify_conf.mode == "descriptors" and desc is None:
                raise ConfigError("this index stores no descriptors; use verification mode 'words'")
            v = verify_pair(
                qf.kpts,
                kpts,
                self.verify_conf,
                desc_q,
                None if desc is None else np.asarray(desc, np.float32),
                qf.words,
                words,
            )
            out.append(v)
            pair_ms = (time.perf_counter() - t_pair) * 1e3
            self.last_verify_ms += pair_ms
            if cache is not None:
                cache[i] = (v, pair_ms)
        return out

    def rerank(
        self,
        qf: QueryFeatures,
        scores: np.ndarray,
        positions: np.ndarray,
        shortlist: int,
        cache: dict | None = None,
        method: str = "fused",
    ) -> list[Match]:
        """The candidates as matches in retrieval order, each with its verification; the best verified one
        moves to the top only when its evidence is decisive (see decisive_winner). Otherwise, for the
        methods with the learned descriptor, XFeat may break its near-ties at the top (vpr.tiebreak)."""
        matches = self._matches(positions, scores)
        for m, v in zip(matches, self.verify(qf, positions[:shortlist], cache)):
            m.verification, m.inliers = v, (None if v is None else v.num_inliers)
        latlon = np.array([[np.nan, np.nan] if m.lat is None else [m.lat, m.lon] for m in matches], float)
        win = decisive_winner([m.inliers or 0 for m in matches], self.verify_conf.min_inliers, latlon=latlon)
        if win is not None:
            matches.insert(0, matches.pop(win))
        elif self.index.xfeat is not None and method in ("netvlad", "fused"):
            self.last_tiebreak_ms = break_ties(self.index, qf, matches, self.index.conf["tiebreak"], cache)
            self.last_verify_ms += self.last_tiebreak_ms
        return matches

    def query(
        self,
        gray: np.ndarray,
        method: str = "fused",
        top_k: int = TOP_K,
        shortlist: int = SHORTLIST,
        rerank: bool = True,
        stage: str = "ann",
        prior: tuple[float, float, float] | None = None,
        return_inliers: bool = False,
    ) -> QueryResult:
        """The full pipeline for one grayscale image."""
        if top_k < 1 or shortlist < 1:
            raise ConfigError("top_k and shortlist must be >= 1")
        qf, timings = self.encode(gray)
        t0 = time.perf_counter()
        scores, pos = self.shortlist(qf, method, max(shortlist, top_k) if rerank else top_k, stage, prior)
        timings["shortlist"] = (time.perf_counter() - t0) * 1e3
        estimate, reason = None, None
        if len(pos) == 0:
            matches, reason = [], "no candidates (no features or an empty shortlist)"
        elif rerank:
            t0 = time.perf_counter()
            matches = self.rerank(qf, scores, pos, shortlist, method=method)
            estimate, reason = estimate_position(matches, self.verify_conf.min_inliers)
            timings["rerank"] = (time.perf_counter() - t0) * 1e3
        else:
            matches, reason = self._matches(pos, scores), "re-ranking disabled"
        if not return_inliers:
            for m in matches:
                if m.verification is not None:
                    m.verification.matches = m.verification.matches[:0]
                    m.verification.inliers = m.verification.inliers[:0]
        timings["total"] = sum(timings.values())
        return QueryResult(matches[:top_k], estimate, len(qf.kpts), timings, reason, qf.kpts)

    @staticmethod
    def decode(data: bytes, source: str, max_pixels: int = DEFAULT_MAX_PIXELS, allowed=None):
        """(image, decode ms) of uploaded bytes under the limits (ImageError otherwise)."""
        t0 = time.perf_counter()
        gray = decode_image(data, source, max_pixels, allowed)
        return gray, (time.perf_counter() - t0) * 1e3

    def query_bytes(
        self,
        data: bytes,
        source: str = "upload",
        max_pixels: int = DEFAULT_MAX_PIXELS,
        allowed: tuple[str, ...] | None = None,
        **kw,
    ) -> QueryResult:
        gray, decode_ms = self.decode(data, source, max_pixels, allowed)
        res = self.query(gray, **kw)
        res.timings_ms = {"decode": decode_ms, **res.timings_ms}
        res.timings_ms["total"] += decode_ms
        return res

    def prepare_addition(
        self,
        data: bytes,
        source: str,
        name: str,
        pos: tuple[float, float] | None = None,
        heading: float | None = None,
        key: str | None = None,
        max_pixels: int = DEFAULT_MAX_PIXELS,
        allowed: tuple[str, ...] | None = None,
        hint: str = "give its position",
    ) -> tuple[dict, QueryFeatures, str]:
        """(metadata row, features, file extension) of an image to add to the index (the service's
        POST /v1/images and `vpr images add`): decoded under the limits, placed at pos or its EXIF GPS,
        encoded; ImageError 422 when it has no position or could never be matched."""
        img = decode_image(data, source, max_pixels, allowed)
        pos = pos if pos is not None else gps_from_bytes(data)
        if pos is None:
            raise ImageError(f"{source}: the image has no EXIF GPS position; {hint}", 422)
        qf, _ = self.encode(img)
        if len(qf.kpts) == 0:
            raise ImageError(f"{source}: the image has no local features, so it could never be matched", 422)
        if self.index.xfeat is not None:
            qf.xfeat = self.index.xfeat.extractor()(img)
        ext = (
            STORED_EXTENSIONS.get(sniff_format(data) or "")
            or Path(source).suffix.lstrip(".").lower()
            or "img"
        )
        return addition_row(name, pos[0], pos[1], heading, key), qf, ext

    def _matches(self, positions: np.ndarray, scores: np.ndarray) -> list[Match]:
        rows = self.index.rows(positions.tolist())
        return [
            Match(r["id"], r["name"], r["lat"], r["lon"], float(s), pos=p)
            for r, s, p in zip(rows, scores.tolist(), positions.tolist())
        ]
