"""Tentative correspondences (descriptor MNN + ratio test, or shared visual words) and RANSAC verification."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import cv2
import numpy as np

from .errors import ConfigError, check_rules, int_rule, number_rule
from .products import dot_int8, dot_uint8
from .registry import Registry, merge_conf

MIN_MATCHES = {"homography": 4, "fundamental": 8}
default_conf = {
    "model": "homography",
    "threshold_px": 6.0,
    "max_iters": 2000,
    "confidence": 0.999,
    "ratio": 0.85,
    "mode": "auto",  # words, descriptors, or auto: descriptors when the vocabulary is too small for words
    "min_inliers": 12,
}


# every value's type and range; the upper bounds bound what one pair costs (a request cannot ask for
# 30 million RANSAC iterations: at 10,000 one pair of 2,000 matches stays well under a second)
MAX_ITERS = 10_000
RULES = {
    "threshold_px": number_rule(0, 100, open_lo=True, closed_hi=True),
    "max_iters": int_rule(1, MAX_ITERS),
    "confidence": number_rule(0, 1, open_lo=True, closed_hi=True),
    "ratio": number_rule(0, 1, open_lo=True, closed_hi=True),
    "min_inliers": int_rule(1, 100_000),
}


def verify_conf(conf: dict | None = None) -> SimpleNamespace:
    """Defaults merged with conf; unknown keys or values fail with the valid ones, and every value must
    be of its type and range (RULES)."""
    out = merge_conf(default_conf, conf, "verification")
    if not isinstance(out.model, str) or out.model not in MIN_MATCHES:
        raise ConfigError(f"unknown geometric model {out.model!r}; valid: {{{','.join(MIN_MATCHES)}}}")
    if not isinstance(out.mode, str) or out.mode not in MODES:
        raise ConfigError(f"unknown matching mode {out.mode!r}; valid: {{{','.join(MODES)}}}")
    try:
        check_rules(vars(out), RULES)
    except ConfigError as exc:
        raise ConfigError(f"verification.{exc}") from None
    return out


def match_mnn_ratio(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.85) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test: matches [M, 2] (index in 0, index in 1).

    One matrix product: 2 a.b - |b|^2 is |a|^2 - |a - b|^2, so its row maxima are the nearest neighbours.
    Descriptors as stored (RootSIFT uint8, a signed feature's int8) take the exact 8-bit product
    (vpr.products); other arrays
    float32, which is exact too for integer values up to 255 in 128 dimensions (every partial sum stays
    below 2^24). Either way the distances are exact and the matches are those of an exact search."""
    return match_mnn_ratio_many(desc0, [desc1], ratio)[0]


def match_mnn_ratio_many(desc0: np.ndarray, others: list, ratio: float = 0.85) -> list[np.ndarray]:
    """match_mnn_ratio(desc0, d) for each d of others, from one product of desc0 with all of them: the
    same matches, in a few calls instead of a few per pair, which is what small sets cost (Nordland's
    32 x 64 frames: two dozen keypoints an image)."""
    desc0, others = np.asarray(desc0), [np.asarray(d) for d in others]
    out = [np.zeros((0, 2), np.int64)] * len(others)
    used = [c for c, d in enumerate(others) if len(d) >= 2]
    if len(desc0) < 1 or not used:
        return out
    sizes = np.array([len(others[c]) for c in used])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    desc1 = others[used[0]] if len(used) == 1 else np.concatenate([others[c] for c in used])
    if desc0.dtype == np.uint8 and desc1.dtype == np.uint8:
        close, shift = dot_uint8(desc0, desc1)  # close + shift[:, None] == a.b
        n0 = np.einsum("ij,ij->i", desc0, desc0, dtype=np.int32) - 2 * shift  # shift folded into |a|^2
        n1 = np.einsum("ij,ij->i", desc1, desc1, dtype=np.int32)
        lowest = np.iinfo(np.int32).min
    elif desc0.dtype == np.int8 and desc1.dtype == np.int8:  # a signed local feature's stored descriptors
        close = dot_int8(desc0, desc1)
        n0 = np.einsum("ij,ij->i", desc0, desc0, dtype=np.int32)
        n1 = np.einsum("ij,ij->i", desc1, desc1, dtype=np.int32)
        lowest = np.iinfo(np.int32).min
    else:
        d0 = np.asarray(desc0, np.float32)
        d1 = np.asarray(desc1, np.float32)
        close, n0, n1 = d0 @ d1.T, np.einsum("ij,ij->i", d0, d0), np.einsum("ij,ij->i", d1, d1)
        lowest = -np.inf
    close *= 2
    close -= n1[None]
    rows = np.arange(len(desc0))[:, None]
    best = _segment_argmax(close, starts, sizes)  # [m, candidates], columns of the whole product
    top = close[rows, best]
    close[rows, best] = lowest
    second = np.maximum.reduceat(close, starts, axis=1)  # each segment's best but one
    close[rows, best] = top
    # squared distances, exact integers, compared in float32 whichever product made them
    near, next_near = (np.maximum(n0[:, None] - x, 0).astype(np.float32) for x in (top, second))
    ok = near <= np.float32(ratio**2) * next_near
    # the way back only for the targets of the matches that passed the ratio test (the mutual check needs
    # nothing else): the nearest row of desc0 to a column maximises 2 a.b - |a|^2
    targets = np.unique(best[ok])
    back = np.full(len(desc1), -1, np.int64)
    if len(targets):
        back[targets] = (close[:, targets] - n0[:, None]).argmax(0)
    ok &= back[best] == rows
    for j, c in enumerate(used):
        keep = np.flatnonzero(ok[:, j])
        out[c] = np.stack([keep, best[keep, j] - starts[j]], axis=1).astype(np.int64)
    return out


def _segment_argmax(values: np.ndarray, starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """The column of each row's maximum within each segment of columns (the first of equal maxima, as
    argmax), [rows, segments]."""
    if len(starts) == 1:
        return values.argmax(1)[:, None]
    top = np.repeat(np.maximum.reduceat(values, starts, axis=1), sizes, axis=1)
    at = np.where(values == top, np.arange(values.shape[1]), values.shape[1])
    return np.minimum.reduceat(at, starts, axis=1)


@dataclass(frozen=True)
class OnceWords:
    """The visual words that occur exactly once in one image, ascending, with their keypoints' indices:
    one side of match_words, made once per query instead of once per candidate."""

    words: np.ndarray
    index: np.ndarray

    @classmethod
    def of(cls, words: np.ndarray) -> OnceWords:
        order = np.argsort(words, kind="stable")
        w = np.asarray(words)[order]
        starts = np.ones(len(w), bool)  # a word's first occurrence in sorted order
        starts[1:] = w[1:] != w[:-1]
        once = starts.copy()  # ... that is also its last
        once[:-1] &= starts[1:]
        return cls(w[once], order[once])


def match_words(words0: np.ndarray | OnceWords, words1: np.ndarray | OnceWords) -> np.ndarray:
    """Correspondences from visual words that occur exactly once in each image (Philbin et al. 2007),
    in ascending word order; either side may come as its OnceWords.

    With a large vocabulary most words are unique per image, so this costs a sort instead of a
    descriptor match; repeated words (bursty texture) are left out since they give ambiguous pairs.
    """
    a = words0 if isinstance(words0, OnceWords) else OnceWords.of(words0)
    b = words1 if isinstance(words1, OnceWords) else OnceWords.of(words1)
    if len(a.words) == 0 or len(b.words) == 0:
        return np.zeros((0, 2), np.int64)
    at = np.minimum(np.searchsorted(a.words, b.words), len(a.words) - 1)
    hit = a.words[at] == b.words
    return np.stack([a.index[at[hit]], b.index[hit]], axis=1).astype(np.int64)


def _by_descriptors(conf, desc0, desc1, words0, words1) -> np.ndarray:
    return match_mnn_ratio(desc0, desc1, conf.ratio)


def _by_words(conf, desc0, desc1, words0, words1) -> np.ndarray:
    return match_words(words0, words1)


# matching modes: tentative correspondences of a pair; `auto` picks one per index (resolve_mode)
MATCHERS = Registry("matching mode", {"descriptors": _by_descriptors, "words": _by_words})
MODES = (*MATCHERS.names(), "auto")
# below this many visual words, words shared once per image are too few to verify a pair (a 6,561-word
# vocabulary gave every Sacre Coeur pair 5 inliers where descriptor matching found 35-49)
AUTO_MIN_WORDS = 20_000


def resolve_mode(mode: str, vocabulary_words: int, has_descriptors: bool) -> str:
    """The matching mode auto stands for, for an index with this vocabulary and stored descriptors."""
    if mode != "auto":
        return mode
    return "descriptors" if has_descriptors and vocabulary_words < AUTO_MIN_WORDS else "words"


@dataclass
class Verification:
    """The outcome of RANSAC for one image pair: inliers [M] bool over matches [M, 2], the model 3x3."""

    num_inliers: int
    num_matches: int
    model: np.ndarray | None = None
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def ransac(pts0: np.ndarray, pts1: np.ndarray, matches: np.ndarray, conf: SimpleNamespace) -> Verification:
    """Fit a homography or fundamental matrix with MAGSAC++ (OpenCV USAC) within a bounded budget."""
    need = MIN_MATCHES[conf.model]
    if len(matches) < need:
        return Verification(0, len(matches), None, matches, np.zeros(len(matches), bool))
    p0 = np.ascontiguousarray(pts0[matches[:, 0], :2], np.float64)
    p1 = np.ascontiguousarray(pts1[matches[:, 1], :2], np.float64)
    try:
        if conf.model == "homography":
            model, mask = cv2.findHomography(
                p0,
                p1,
                cv2.USAC_MAGSAC,
                conf.threshold_px,
                maxIters=int(conf.max_iters),
                confidence=conf.confidence,
            )
        else:
            model, mask = cv2.findFundamentalMat(
                p0, p1, cv2.USAC_MAGSAC, conf.threshold_px, conf.confidence, int(conf.max_iters)
            )
    except cv2.error:  # degenerate configurations (all points collinear or identical)
        model, mask = None, None
    if model is None or mask is None or model.shape != (3, 3):
        return Verification(0, len(matches), None, matches, np.zeros(len(matches), bool))
    inliers = mask.ravel().astype(bool)
    return Verification(int(inliers.sum()), len(matches), model, matches, inliers)


def verify_pair(
    kpts0, kpts1, conf: SimpleNamespace, desc0=None, desc1=None, words0=None, words1=None
) -> Verification:
    """Tentative matches in conf.mode (auto, unresolved here: descriptors when given), then RANSAC: one
    pair's geometric verification (a shortlist of small descriptor sets is matched at once by
    match_mnn_ratio_many, then each pair goes to the same ransac)."""
    mode = resolve_mode(conf.mode, 0, desc0 is not None)
    matches = MATCHERS.get(mode)(conf, desc0, desc1, words0, words1)
    return ransac(kpts0, kpts1, matches, conf)
