"""`vpr query --show`: the query beside its top matches, with RANSAC inlier lines and distances."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from . import geo
from .errors import VprError
from .images import read_gray, resize_max_side

TILE_H = 320


def _tile(gray: np.ndarray, resize_max: int) -> tuple[np.ndarray, float]:
    """Colour tile of an image and the factor from feature coordinates to tile pixels."""
    img, _ = resize_max_side(gray, resize_max)
    f = TILE_H / img.shape[0]
    return cv2.cvtColor(cv2.resize(img, (int(img.shape[1] * f), TILE_H)), cv2.COLOR_GRAY2BGR), f


def draw_result(
    index,
    query_path,
    gray: np.ndarray,
    res,
    out: Path,
    extractor,
    top: int = 3,
    query_latlon: tuple[float, float] | None = None,
    min_inliers: int = 12,
) -> Path:
    """Write a PNG with one row per top match: query | match, with the RANSAC inliers drawn as lines
    (green for a verified candidate, red below min_inliers) and the distance to the query's position."""
    rmax = extractor.conf.resize_max
    qtile, qf = _tile(gray, rmax)
    rows = [
        _row(index, m, rank, qtile, qf, res.query_kpts, rmax, query_latlon, min_inliers)
        for rank, m in enumerate(res.matches[:top], 1)
    ]
    if not rows:
        rows = [np.hstack([qtile, np.zeros_like(qtile)])]
        cv2.putText(rows[0], "no match", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2)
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


def _row(index, m, rank: int, qtile, qf: float, qkpts, rmax, query_latlon, min_inliers: int) -> np.ndarray:
    """query | match, the inliers as lines, the match's rank, id, score, inliers and distance."""
    row = index.row(m.pos)
    try:
        dtile, df = _tile(read_gray(row["path"]), rmax)
    except VprError:  # the database image may have moved: draw a blank tile
        dtile, df = np.zeros_like(qtile), 1.0
    canvas = np.hstack([qtile, dtile])
    v = m.verification
    # green when the candidate verified (counts for re-ranking), red when RANSAC's inliers are too few
    colour = (0, 220, 0) if m.inliers is not None and m.inliers >= min_inliers else (0, 0, 230)
    if v is not None and len(v.matches):
        dk = index.features(m.pos)[0]
        for (a, b), inl in zip(v.matches, v.inliers):
            if inl:
                p0 = tuple(int(c) for c in qkpts[a, :2] * qf)
                p1 = (int(dk[b, 0] * df) + qtile.shape[1], int(dk[b, 1] * df))
                cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
    text = f"#{rank} id {m.id} score {m.score:.3f} inliers {m.inliers}"
    if query_latlon and m.lat is not None:
        text += f" {float(geo.haversine_m(*query_latlon, m.lat, m.lon)):.0f} m away"
    cv2.putText(canvas, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 255), 2, cv2.LINE_AA)
    return canvas


DRAWING_EXTENSIONS = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


def check_drawing_path(out: Path) -> None:
    """VprError unless out can be a drawing: an image extension, in a folder that exists (checked before
    the query runs, so a typo costs nothing)."""
    if out.suffix.lower() not in DRAWING_EXTENSIONS:
        raise VprError(f"--show: {out} needs an image extension ({', '.join(DRAWING_EXTENSIONS)})")
    if not out.parent.is_dir():
        raise VprError(f"--show: the folder {out.parent} does not exist")
