"""A COLMAP model (pycolmap) against what its photos say: their GPS as metres east/north of UTM
(`gps_enu`), the model moved onto it (`geo_register`), and its health (`model_health`, vpr.sfm_check's
rules on the model's cameras)."""

from __future__ import annotations

import numpy as np

from .log import logger
from .sfm_check import GPS_ALIGN_M, Health, check_model, similarity_to_gps


def gps_enu(images) -> tuple[np.ndarray, dict | None]:
    """[n, 3] positions of photos in metres east, north (and up: 0) of the first geotagged one's UTM
    position, NaN where a photo has none; the frame ({"frame", "zone", "origin"}), None without GPS."""
    from . import geo

    out = np.full((len(images), 3), np.nan)
    first = next((im for im in images if im.lat is not None and im.lon is not None), None)
    if first is None:
        return out, None
    e0, n0, zone = geo.latlon_to_utm(first.lat, first.lon)
    for i, im in enumerate(images):
        if im.lat is not None and im.lon is not None:
            e, n, _ = geo.latlon_to_utm(im.lat, im.lon, zone)
            out[i] = (e - e0, n - n0, 0.0)
    return out, {"frame": "enu", "zone": zone, "origin": [round(e0, 3), round(n0, 3)]}


def _registered(model, names: list[str]) -> tuple[list[int], list]:
    """(indices into names, pycolmap images) of the photos the model registered, in names' order."""
    by_name = {model.images[i].name: model.images[i] for i in model.reg_image_ids()}
    rows = [i for i, name in enumerate(names) if name in by_name]
    return rows, [by_name[names[i]] for i in rows]


def geo_register(pycolmap, model, names: list[str], enu: np.ndarray, frame: dict | None) -> dict | None:
    """Move a model onto its photos' GPS (enu, frame: gps_enu's; a robust similarity), in place; the
    frame it is now in with how many photos aligned it, or None (no GPS, fewer than 3 registered photos
    with GPS, or no similarity fits them)."""
    if frame is None:
        return None
    rows, reg = _registered(model, names)
    keep = [j for j, i in enumerate(rows) if np.isfinite(enu[i]).all()]
    if len(keep) < 3:
        logger.warning(
            "%d registered photos have GPS: the model is left in its own frame (3 are needed)", len(keep)
        )
        return None
    reg = [reg[j] for j in keep]
    centres = np.array([im.projection_center() for im in reg])
    ups = np.array([-im.cam_from_world().rotation.matrix()[1] for im in reg])  # camera y points down
    found = similarity_to_gps(centres, ups, enu[[rows[j] for j in keep]])
    if found is None:
        logger.warning("no similarity maps the model onto its photos' GPS: it is left in its own frame")
        return None
    scale, rot, shift, inliers = found
    model.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rot), shift))
    logger.info(
        "model aligned onto the GPS of %d of its %d geotagged photos (metres east/north of UTM %s)",
        int(inliers.sum()),
        len(keep),
        frame["zone"],
    )
    return {**frame, "aligned_photos": int(inliers.sum()), "scale": round(float(scale), 6)}


def model_health(model, names: list[str], enu: np.ndarray, exif: np.ndarray, geo: dict | None) -> Health:
    """check_model on a model's registered photos: their centres (metres when geo-registered) against
    their GPS (enu: gps_enu's), their refined focal lengths against their EXIF ones (exif [n] px, NaN:
    none)."""
    rows, reg = _registered(model, names)
    centres = np.array([im.projection_center() for im in reg]).reshape(-1, 3)
    focal = np.array([model.cameras[im.camera_id].mean_focal_length() for im in reg])
    gps = enu[rows] if geo is not None else None
    health = check_model([names[i] for i in rows], centres, gps, focal, exif[rows], photos=len(names))
    with_gps = int(np.isfinite(enu[rows]).all(axis=1).sum())
    if geo is None and with_gps >= 3:  # geotagged, yet no similarity brings the model onto the walk
        health.problems.insert(
            0,
            f"the model cannot be aligned onto its photos' GPS (no similarity brings 3 of the {with_gps} "
            f"geotagged photos within {GPS_ALIGN_M:g} m): its shape is not the walk's",
        )
    return health
