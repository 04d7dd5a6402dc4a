"""What a structure-from-motion model says against what its photos say: a model can register every photo
with a small reprojection error and still be wrong (cameras that collapse onto one centre while the
photos walk down a street, focal lengths far from the lens's). `vpr sfm` geo-registers a model of
geotagged photos (a similarity onto their GPS positions, in metres east/north of the walk's first photo's
UTM position) and reports every disagreement found here instead of calling the model healthy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GPS_ALIGN_M = 10.0  # a photo within this of its GPS after the similarity is an inlier of it
# a registered camera and its GPS after alignment: phone GPS is good to ~5 m along a street
GPS_MEDIAN_M = 10.0  # a median error above this: the model's shape is not the walk's
GPS_MAX_M = 30.0  # one photo's error above this: that camera is misplaced
# centres that collapse: photos at least this far apart by GPS ...
COLLAPSE_GPS_M = 5.0
# ... whose centres are closer than this fraction of their GPS distance (or, without GPS, within this
# fraction of the model's extent of another camera)
COLLAPSE_RATIO = 0.1
COLLAPSE_EXTENT = 0.005
FOCAL_RATIO = 1.25  # a focal length beyond 1/1.25..1.25 of the EXIF one
# ... all off by one factor (their spread within this), in a model that agrees with GPS: the EXIF value
# is the likelier one to be wrong (a 35 mm equivalent rounded or made up by the phone), said as a note
FOCAL_CONSISTENT = 1.15
MIN_REGISTERED = 0.5  # a model of fewer of the photos than this is not a model of them


@dataclass
class Health:
    """The model's disagreements with its photos (`problems`, one line each; none: healthy) and the
    measurements behind them."""

    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # disagreements the model's other evidence explains
    gps_error_m: dict | None = None  # {"median", "max", "photos"} after alignment, None: no GPS
    focal_ratio: dict | None = None  # {"min", "max", "photos"} of refined / EXIF focal length
    collapsed: list[str] = field(default_factory=list)  # photos that share a centre they should not

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        return {
            "ok": self.ok,
            "problems": self.problems,
            "notes": self.notes,
            "gps_error_m": self.gps_error_m,
            "focal_ratio": self.focal_ratio,
            "collapsed": self.collapsed,
        }


def check_model(
    names: list[str],
    centres: np.ndarray,
    gps: np.ndarray | None = None,
    focal: np.ndarray | None = None,
    exif_focal: np.ndarray | None = None,
    photos: int | None = None,
) -> Health:
    """The health of a model's registered photos: names [n], camera centres [n, 3] (metres when gps is
    given: the model aligned onto it), gps [n, 3] (NaN rows: no position), each photo's refined focal
    length and its EXIF one in pixels [n] (NaN: none); photos: how many the model was made from."""
    health = Health()
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    if photos is not None and len(names) < MIN_REGISTERED * photos:
        health.problems.append(
            f"the model holds only {len(names)} of the {photos} photos: the others did not register"
        )
    has_gps = gps is not None and np.isfinite(np.asarray(gps, np.float64)).all(axis=1).any()
    if has_gps:
        gps = np.asarray(gps, np.float64)
        known = np.isfinite(gps).all(axis=1)
        err = np.linalg.norm(centres[known] - gps[known], axis=1)
        health.gps_error_m = {
            "median": round(float(np.median(err)), 2),
            "max": round(float(err.max()), 2),
            "photos": int(known.sum()),
        }
        if err.max() > GPS_MAX_M or np.median(err) > GPS_MEDIAN_M:
            worst = names[int(np.nonzero(known)[0][int(np.argmax(err))])]
            health.problems.append(
                f"camera centres disagree with the photos' GPS after alignment: median {np.median(err):.1f} m,"
                f" max {err.max():.1f} m ({worst}); more than {GPS_MEDIAN_M:g} m median or {GPS_MAX_M:g} m"
                " for one photo means the model's shape is not the walk's"
            )
        health.collapsed = _collapsed_by_gps(names, centres, gps, known)
    else:
        health.collapsed = _collapsed_by_extent(names, centres)
    if health.collapsed:
        c = health.collapsed
        listed = ", ".join(c[:4]) + (", ..." if len(c) > 4 else "")
        why = (
            f"though their GPS positions are {COLLAPSE_GPS_M:g} m or more apart"
            if has_gps
            else "(a panorama from one spot, or a degenerate model)"
        )
        health.problems.append(f"{len(c)} photos share one camera centre ({listed}) {why}")
    if focal is not None and exif_focal is not None:
        focal, exif_focal = np.asarray(focal, np.float64), np.asarray(exif_focal, np.float64)
        known = np.isfinite(exif_focal) & (exif_focal > 0)
        if known.any():
            ratio = focal[known] / exif_focal[known]
            health.focal_ratio = {
                "min": round(float(ratio.min()), 3),
                "max": round(float(ratio.max()), 3),
                "photos": int(known.sum()),
            }
            far = np.nonzero((ratio > FOCAL_RATIO) | (ratio < 1 / FOCAL_RATIO))[0]
            if len(far):
                i = int(far[np.argmax(np.abs(np.log(np.maximum(ratio[far], 1e-9))))])
                j = int(np.nonzero(known)[0][i])
                line = (
                    f"{len(far)} photos' focal lengths are far from their EXIF ones (e.g. {names[j]}: "
                    f"{focal[j]:.0f} px, EXIF {exif_focal[j]:.0f} px; beyond {FOCAL_RATIO:g}x)"
                )
                consistent = ratio.max() / ratio.min() <= FOCAL_CONSISTENT
                if consistent and has_gps and not health.problems:
                    health.notes.append(
                        f"{line}, all by one factor ({ratio.min():.2f}-{ratio.max():.2f}) in a model that "
                        "agrees with GPS: the EXIF focal length is the likelier one to be wrong"
                    )
                else:
                    health.problems.append(line)
    return health


def _collapsed_by_gps(names, centres, gps, known) -> list[str]:
    """Photos with another photo at least COLLAPSE_GPS_M away by GPS whose centre is closer to theirs
    than COLLAPSE_RATIO of that distance."""
    idx = np.nonzero(known)[0]
    g, c = gps[idx], centres[idx]
    dg = np.linalg.norm(g[:, None] - g[None], axis=2)
    dc = np.linalg.norm(c[:, None] - c[None], axis=2)
    bad = (dg >= COLLAPSE_GPS_M) & (dc < COLLAPSE_RATIO * dg)
    return [names[int(idx[i])] for i in np.nonzero(bad.any(axis=1))[0]]


def _collapsed_by_extent(names, centres) -> list[str]:
    """Without GPS: photos whose centre is within COLLAPSE_EXTENT of the model's extent (the median
    distance between centres) of another's, when at least three do."""
    if len(centres) < 3:
        return []
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    extent = float(np.median(d[np.triu_indices(len(d), 1)]))
    if extent <= 0:
        return list(names)
    np.fill_diagonal(d, np.inf)
    close = np.nonzero(d.min(axis=1) < COLLAPSE_EXTENT * extent)[0]
    return [names[int(i)] for i in close] if len(close) >= 3 else []


def umeyama(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity (scale, R, t) with y ~ scale * R @ x + t (Umeyama 1991)."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    u, s, vt = np.linalg.svd(yc.T @ xc / len(x))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ d @ vt
    var = float((xc**2).sum(1).mean())
    scale = float(np.trace(np.diag(s) @ d) / var) if var > 0 else 1.0
    return scale, r, my - scale * r @ mx


def similarity_to_gps(
    centres: np.ndarray,
    ups: np.ndarray,
    gps: np.ndarray,
    max_error: float = GPS_ALIGN_M,
    trials: int = 500,
    seed: int = 0,
):
    """(scale, R, t, inliers) mapping a model onto its photos' GPS (metres east, north, up), or None when
    fewer than 3 photos agree within max_error. Robust (RANSAC over triplets of cameras, then a refit on
    the inliers) and deterministic (seeded). A walk down a street is nearly a line, which leaves the roll
    about it free: the refit also asks each camera's up direction (ups [n, 3], unit, in the model) to point
    up, as photos taken by someone walking do on average."""
    c, g = np.asarray(centres, np.float64), np.asarray(gps, np.float64)
    n = len(c)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    best = np.zeros(n, bool)
    for _ in range(trials if n > 3 else 1):
        pick = rng.choice(n, 3, replace=False)
        s, r, t = umeyama(c[pick], g[pick])
        inl = np.linalg.norm((s * (r @ c.T)).T + t - g, axis=1) < max_error
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return None
    for _ in range(3):  # refit on the inliers with the up constraint, then take the inliers again
        s, _, _ = umeyama(c[best], g[best])
        h = 10.0  # metres: an up point above each camera, at the scale found
        x = np.concatenate([c[best], c[best] + np.asarray(ups)[best] * (h / s)])
        y = np.concatenate([g[best], g[best] + [0.0, 0.0, h]])
        s, r, t = umeyama(x, y)
        inl = np.linalg.norm((s * (r @ c.T)).T + t - g, axis=1) < max_error
        if inl.sum() < 3 or (inl == best).all():
            break
        best = inl
    return s, r, t, best
