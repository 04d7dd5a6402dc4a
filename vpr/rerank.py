"""What geometric verification may change: the decisive-winner rule that lets a verified candidate move
to the top of a shortlist, and the position estimate from the verified matches (or why there is none)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geo
from .options import default_conf
from .verify import Verification

# the defaults of query.decisive_ratio and query.consistent_m (vpr.options), for callers without options
DECISIVE_RATIO, CONSISTENT_M = default_conf["decisive_ratio"], default_conf["consistent_m"]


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
