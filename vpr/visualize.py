"""`vpr query --show`: the query beside its top matches, with RANSAC inlier lines and distances."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from . import geo
from .errors import VprError
from .images import read_image, resize_max_side
from .options import default_conf

TILE_H = 320


def _tile(image: np.ndarray, resize_max: int) -> tuple[np.ndarray, float]:
    """Colour tile of an image (BGR or grey) and the factor from local-feature coordinates (the image at
    resize_max) to tile pixels."""
    img, _ = resize_max_side(image, resize_max)
    f = TILE_H / img.shape[0]
    tile = cv2.resize(img, (int(img.shape[1] * f), TILE_H))
    return (cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR) if tile.ndim == 2 else tile), f


def _xfeat_scale(shape: tuple[int, ...], long_side: int, tile_w: int) -> tuple[float, float]:
    """(fx, fy) from XFeat keypoints (found on the image resized to long_side, sides multiples of 32)
    to tile pixels."""
    h0, w0 = shape[:2]
    s = long_side / max(h0, w0)
    w, h = max(32, int(w0 * s) // 32 * 32), max(32, int(h0 * s) // 32 * 32)
    return tile_w / w, TILE_H / h


MAX_ROWS = 10


def draw_result(
    index,
    image: np.ndarray,
    res,
    out: Path,
    extractor,
    top: int | None = None,
    query_latlon: tuple[float, float] | None = None,
    min_inliers: int = 12,
    tiebreak: dict | None = None,
) -> Path:
    """Write a picture with one row per match (every match answered, at most MAX_ROWS): query | match in
    colour, with the evidence that ranked it drawn as lines: RootSIFT's RANSAC inliers (green when the
    candidate verified, red below min_inliers), or, for candidates the XFeat tie-break matched, the XFeat
    matches it counted (cyan; tiebreak: the query's tie-break options, default the query defaults'). Labels say rank, id, score, inliers and, when the query's own position is known (its
    GPS or benchmark name), the distance from it."""
    rmax = extractor.conf.resize_max
    qtile, qf = _tile(image, rmax)
    query_xfeat = None
    if index.xfeat is not None and any(m.xfeat_inliers is not None for m in res.matches):
        query_xfeat = index.xfeat.extractor()(image)
    shown = res.matches[: min(top or len(res.matches), MAX_ROWS)]
    rows = [
        _row(
            index,
            m,
            rank,
            (qtile, qf, image.shape),
            res.query_kpts,
            rmax,
            query_latlon,
            min_inliers,
            query_xfeat,
            tiebreak or default_conf["tiebreak"],
        )
        for rank, m in enumerate(shown, 1)
    ]
    if not rows:
        rows = [np.hstack([qtile, np.zeros_like(qtile)])]
        _label(rows[0], "no match")
    width = max(r.shape[1] for r in rows)
    img = np.vstack([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows])
    check_drawing_path(out)
    try:
        written = cv2.imwrite(str(out), img)
    except cv2.error:
        written = False
    if not written:
        raise VprError(f"--show: could not write {out}")
    return out


def _label(canvas: np.ndarray, text: str, y: int = 8) -> None:
    """White text on a black band: readable on bright sky and dark night alike."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
    cv2.rectangle(canvas, (4, y - 4), (12 + w, y + h + base + 2), (0, 0, 0), -1)
    cv2.putText(canvas, text, (8, y + h), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)


def _row(
    index, m, rank: int, query, qkpts, rmax, query_latlon, min_inliers: int, query_xfeat, tiebreak: dict
) -> np.ndarray:
    """query | match with the evidence that ranked the match drawn as lines, and its label."""
    from .features.evidence import evidence_matches

    qtile, qf, qshape = query
    row = index.row(m.pos)
    try:
        dimg = read_image(row["path"])
        dtile, df = _tile(dimg, rmax)
    except VprError:  # the database image may have moved: a blank tile, said on it
        dimg, dtile, df = None, np.zeros_like(qtile), 1.0
    canvas = np.hstack([qtile, dtile])
    off = qtile.shape[1]
    text = f"#{rank} id {m.id} score {m.score:.3f}"
    if m.xfeat_inliers is not None and query_xfeat is not None and dimg is not None:
        # the tie-break's evidence: XFeat matched again, the matches it counted drawn
        dk, dd = index.xfeat_features(m.pos)
        matches, counted = evidence_matches(query_xfeat, (dk, dd), tiebreak, index.xfeat.options["long_side"])
        (qx, qy), (dx, dy) = (
            _xfeat_scale(qshape, index.xfeat.options["long_side"], off),
            _xfeat_scale(dimg.shape, index.xfeat.options["long_side"], dtile.shape[1]),
        )
        for (a, b), inl in zip(matches, counted):
            if inl:
                p0 = (int(query_xfeat[0][a, 0] * qx), int(query_xfeat[0][a, 1] * qy))
                p1 = (int(dk[b, 0] * dx) + off, int(dk[b, 1] * dy))
                cv2.line(canvas, p0, p1, (255, 220, 0), 1, cv2.LINE_AA)
        text += f" xfeat {m.xfeat_inliers} (tie-break)"
    else:
        v = m.verification
        # green when the candidate verified (counts for re-ranking), red when RANSAC's inliers are too few
        colour = (0, 220, 0) if m.inliers is not None and m.inliers >= min_inliers else (0, 0, 230)
        if v is not None and len(v.matches):
            dk = index.features(m.pos)[0]
            for (a, b), inl in zip(v.matches, v.inliers):
                if inl:
                    p0 = tuple(int(c) for c in qkpts[a, :2] * qf)
                    p1 = (int(dk[b, 0] * df) + off, int(dk[b, 1] * df))
                    cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
        text += f" inliers {m.inliers}"
    if query_latlon and m.lat is not None:
        text += f", {float(geo.haversine_m(*query_latlon, m.lat, m.lon)):.0f} m from the query's own GPS"
    if dimg is None:
        text += " (image file missing)"
    _label(canvas, text)
    return canvas


DRAWING_EXTENSIONS = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


def check_drawing_path(out: Path) -> None:
    """VprError unless out can be a drawing: an image extension, in a folder that exists (checked before
    the query runs, so a typo costs nothing)."""
    if out.suffix.lower() not in DRAWING_EXTENSIONS:
        raise VprError(f"--show: {out} needs an image extension ({', '.join(DRAWING_EXTENSIONS)})")
    if not out.parent.is_dir():
        raise VprError(f"--show: the folder {out.parent} does not exist")
