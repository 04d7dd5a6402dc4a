"""What a pair of images' XFeat features say of each other: the tie-break's evidence (vpr.tiebreak), which
loop closure (vpr.loops) and the index's calibration (vpr.calibrate) count too. `displacement`: of the
mutual nearest neighbours, the most that agree on one image displacement (the weak geometric consistency
of Jegou et al., ECCV 2008, on translation; no sampling); `ransac`: MAGSAC fundamental-matrix inliers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..verify import ransac, verify_conf
from .xfeat import mutual_matches

RANSAC = verify_conf({"model": "fundamental", "threshold_px": 2.0})


def xfeat_inliers(
    query: tuple[np.ndarray, np.ndarray], other: tuple[np.ndarray, np.ndarray], seed: int = 0
) -> int:
    """The XFeat inliers of two images' (kpts, desc): mutual nearest neighbours, MAGSAC fundamental; with
    seed > 0 on the matches shuffled by it (RANSAC draws other samples: what vpr.tiebreak.confirmed asks)."""
    return seeded_inliers(query[0], other[0], mutual_matches(query[1], other[1]), seed)


def consistent_mask(
    kpts0: np.ndarray, kpts1: np.ndarray, matches: np.ndarray, window_px: float
) -> np.ndarray:
    """Which of matches [M, 2] are the most that agree on one displacement (kpts1 - kpts0): those within
    window_px / 2 in x and in y of the displacement of the match that has the most such neighbours (the
    first of equals in a stable order of the displacements, so any order of the matches gives the same
    set)."""
    out = np.zeros(len(matches), bool)
    if not len(matches):
        return out
    d = kpts1[matches[:, 1], :2].astype(np.float64) - kpts0[matches[:, 0], :2].astype(np.float64)
    order = np.lexsort((d[:, 1], d[:, 0]))  # the centre chosen among equals does not follow the input order
    d, half = d[order], window_px / 2
    # sorted by x, each match's neighbours in x are one run: the pairs of those runs (widened by a hair,
    # so rounding leaves none out) are the only ones tested, not all M^2 (6x faster at 300 matches)
    pad = half + 1e-9 * (1.0 + abs(half) + float(np.abs(d[:, 0]).max()))
    lo = np.searchsorted(d[:, 0], d[:, 0] - pad, "left")
    runs = np.maximum(np.searchsorted(d[:, 0], d[:, 0] + pad, "right") - lo, 0)  # none for a negative window
    a = np.repeat(np.arange(len(d)), runs)
    b = np.arange(len(a)) - np.repeat(np.cumsum(runs) - runs - lo, runs)
    near = (np.abs(d[a] - d[b]) <= half).all(1)
    centre = int(np.argmax(np.bincount(a[near], minlength=len(d))))
    out[order] = (np.abs(d - d[centre]) <= half).all(1)
    return out


def evidence_count(conf: dict, long_side: float) -> Callable | None:
    """The tie-break's count(query, other) for its options conf (query.tiebreak) on XFeat images of longer
    side long_side: the displacement consensus, or None for RANSAC's inliers (evidence `ransac`)."""
    if conf["evidence"] == "ransac":
        return None

    def count(query: tuple[np.ndarray, np.ndarray], other: tuple[np.ndarray, np.ndarray]) -> int:
        return int(evidence_matches(query, other, conf, long_side)[1].sum())

    return count


def evidence_matches(query, other, conf: dict, long_side: float) -> tuple[np.ndarray, np.ndarray]:
    """(the XFeat mutual matches [M, 2] of two images' (kpts, desc), which of them are the tie-break's
    evidence under its options conf): what `vpr query --show` draws."""
    m = mutual_matches(query[1], other[1])
    if conf["evidence"] == "ransac":
        return m, ransac(query[0], other[0], m, RANSAC).inliers
    return m, consistent_mask(query[0], other[0], m, float(conf["window"]) * float(long_side))


def seeded_inliers(kpts0: np.ndarray, kpts1: np.ndarray, matches: np.ndarray, seed: int = 0) -> int:
    """The tie-break's RANSAC inliers of matches [M, 2]; seed > 0 shuffles them first (another draw)."""
    if seed:
        matches = matches[np.random.default_rng(seed).permutation(len(matches))]
    return ransac(kpts0, kpts1, matches, RANSAC).num_inliers
