"""A query's 6-DoF camera pose against a model-backed index (`vpr index --sfm`), hloc's localization step:
the query's RootSIFT matched to the best retrieved database images (mutual nearest neighbours + ratio
test, vpr.verify), each match to a keypoint with a 3D point a 2D-3D correspondence, then PnP + RANSAC
(OpenCV: P3P samples, Levenberg-Marquardt refinement on the inliers).

The query's intrinsics: a pinhole camera centred in the image, its focal length from EXIF (35 mm
equivalent, or focal length and focal-plane resolution) when the photo has one; else COLMAP's prior
(1.2 x the longer side) refined by the search that keeps the focal length with the most inliers."""

from __future__ import annotations

import io
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .colmap import camera_centre, feature_scale, quaternion, to_colmap
from .runtime import check_deadline
from .verify import match_mnn_ratio

default_conf = {
    "candidates": 10,  # retrieved database images the query is matched to
    "threshold_px": 8.0,  # RANSAC reprojection threshold, in the query's full-image pixels
    "min_inliers": 15,  # PnP inliers a pose needs
    "iterations": 5000,
    "focal_prior": 1.2,  # x the longer side, without an EXIF focal length (COLMAP's default)
    "focal_search": True,  # without EXIF: the focal length with the most inliers, from 0.5 to 2 x the prior
}
FOCAL_STEPS = np.geomspace(0.5, 2.0, 9)
MIN_CORRESPONDENCES = 6


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera in the full image (COLMAP's pixel convention); source: exif, prior, estimated or
    model (the scene model's focal length of the same camera, vpr.pose.calibrated)."""

    f: float
    cx: float
    cy: float
    width: int
    height: int
    source: str

    def K(self, f: float | None = None) -> np.ndarray:
        f = self.f if f is None else f
        return np.array([[f, 0, self.cx], [0, f, self.cy], [0, 0, 1.0]])

    def to_dict(self) -> dict:
        return {
            "model": "PINHOLE",
            "width": self.width,
            "height": self.height,
            "params": [round(self.f, 3), round(self.f, 3), self.cx, self.cy],
            "source": self.source,
        }


def exif_focal_px(data: bytes | str | Path, width: int, height: int) -> float | None:
    """The focal length in pixels of an image width x height decoded from a photo (which may be a reduced
    decode of it), from the photo's EXIF (35 mm equivalent, else focal length over the focal plane's
    resolution), or None. data: the photo's bytes or its path (then only its header is read)."""
    from PIL import ExifTags, Image

    tag = ExifTags.Base
    try:
        with Image.open(io.BytesIO(data) if isinstance(data, bytes) else data) as im:
            exif = im.getexif().get_ifd(ExifTags.IFD.Exif)
            stored = max(im.size)
    except Exception:  # noqa: BLE001 - no EXIF, or one PIL cannot parse: no focal length
        return None
    f = None
    f35 = exif.get(tag.FocalLengthIn35mmFilm)
    if f35 and float(f35) > 0:
        f = float(f35) / 36.0 * stored
    else:
        f_mm, xres = exif.get(tag.FocalLength), exif.get(tag.FocalPlaneXResolution)
        unit = exif.get(tag.FocalPlaneResolutionUnit, 2)
        if f_mm and xres and float(f_mm) > 0 and float(xres) > 0:
            mm = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(int(unit), 25.4)
            f = float(f_mm) * float(xres) / mm
    return None if f is None else f * max(width, height) / stored


def intrinsics(
    width: int, height: int, data: bytes | str | Path | None = None, prior: float = 1.2
) -> Intrinsics:
    f = exif_focal_px(data, width, height) if data else None
    source = "exif" if f else "prior"
    return Intrinsics(f or prior * max(width, height), width / 2, height / 2, width, height, source)


def calibrated(camera: Intrinsics, scene) -> Intrinsics:
    """camera with the model's focal length when its EXIF one is a database camera's (scene: the index's
    vpr.index.scene.SceneArrays): `vpr sfm` refined that camera's focal length on every photo it took,
    which a forward walk can move far from the lens's nominal one (Lund: 749 px for EXIF's 996), and a pose
    computed with the nominal one is off along the view by as much (10 m there). source `model`; camera
    unchanged otherwise."""
    if camera.source != "exif" or scene is None:
        return camera
    long_side = max(camera.width, camera.height)
    found = scene.calibrated_focal(camera.f / long_side, long_side / min(camera.width, camera.height))
    return camera if found is None else replace(camera, f=found * long_side, source="model")


@dataclass
class Pose:
    """The camera's pose in the model's frame: R, t world to camera (COLMAP's cam_from_world), its centre,
    the PnP inliers of the correspondences, the intrinsics used, and which database images supported it."""

    R: np.ndarray
    t: np.ndarray
    inliers: int
    correspondences: int
    camera: Intrinsics
    reprojection_px: float
    images: list[int] = field(default_factory=list)  # positions of the database images with inliers

    @property
    def centre(self) -> np.ndarray:
        return camera_centre(self.R, self.t)

    def to_dict(self, ids=None) -> dict:
        out = {
            "qvec": [round(float(v), 8) for v in quaternion(self.R)],
            "tvec": [round(float(v), 6) for v in self.t],
            "centre": [round(float(v), 6) for v in self.centre],
            "inliers": self.inliers,
            "correspondences": self.correspondences,
            "reprojection_px": round(self.reprojection_px, 3),
            "camera": self.camera.to_dict(),
        }
        if ids is not None:
            out["images"] = [int(i) for i in ids]
        return out


def correspondences(index, qkpts, qdesc, positions, ratio: float, known: dict | None = None):
    """(query keypoint indices [M], 3D points [M, 3], database position of each [M]) of the query's matches
    to keypoints with a 3D point in the images at positions; one per query keypoint (its first). known:
    the matches [M, 2] verification already made per position (the same matching: descriptors, ratio)."""
    idx, pts, src = [], [], []
    for pos in positions:
        posed = index.scene.get(int(pos))
        if posed is None:
            continue
        has = np.isfinite(posed.xyz[:, 0])
        if not has.any():
            continue
        m = (known or {}).get(int(pos))
        if m is None:
            _, _, desc = index.features(int(pos))
            if desc is None:
                continue
            m = match_mnn_ratio(qdesc, desc, ratio)
        m = m[has[m[:, 1]]]
        idx.append(m[:, 0])
        pts.append(posed.xyz[m[:, 1]])
        src.append(np.full(len(m), int(pos)))
    if not idx:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
    idx, pts, src = np.concatenate(idx), np.concatenate(pts), np.concatenate(src)
    _, first = np.unique(idx, return_index=True)
    return idx[first], pts[first], src[first]


def _pnp(p2, p3, K, conf):
    """(inlier mask, R, t) of RANSAC PnP with K, or None."""
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            p3,
            p2,
            K,
            None,
            iterationsCount=int(conf["iterations"]),
            reprojectionError=float(conf["threshold_px"]),
            confidence=0.9999,
            flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 4:
        return None
    mask = np.zeros(len(p2), bool)
    mask[inl.ravel()] = True
    try:
        rvec, tvec = cv2.solvePnPRefineLM(p3[mask], p2[mask], K, None, rvec, tvec)
    except cv2.error:
        pass
    R = cv2.Rodrigues(rvec)[0]
    return _consensus(p2, p3, R, tvec.ravel(), K[0, 0], K[:2, 2], conf)


def _project(p3, R, t, f, c) -> tuple[np.ndarray, np.ndarray]:
    """(pixels [N, 2], depths [N]) of 3D points seen by the pinhole camera (R, t, focal f, centre c)."""
    cam = p3 @ R.T + t
    return cam[:, :2] / np.maximum(cam[:, 2:], 1e-9) * f + c, cam[:, 2]


def _consensus(p2, p3, R, t, f, c, conf):
    """(inlier mask, R, t, mean inlier error): the points in front of the camera within the threshold."""
    proj, depth = _project(p3, R, t, f, c)
    err = np.linalg.norm(proj - p2, axis=1)
    mask = (depth > 0) & (err < float(conf["threshold_px"]))
    return mask, R, t, float(np.mean(err[mask])) if mask.any() else np.inf


def localize(index, qkpts, qdesc, positions, camera: Intrinsics, conf: dict, ratio: float = 0.85, known=None):
    """(Pose or None, why there is none) of a query (its keypoints in feature pixels, scaled to the full
    image by camera's size) against the database images at positions (retrieval order); known: matches
    already made per position (correspondences)."""
    if index.scene is None:
        return None, "the index was built without --sfm: it has no 3D model to compute a pose against"
    if index.local.desc is None:
        return (
            None,
            "the index keeps no local descriptors (local.store_descriptors is false): no 2D-3D matches",
        )
    positions = [int(p) for p in positions[: int(conf["candidates"])]]
    qi, p3, src = correspondences(index, qkpts, qdesc, positions, ratio, known)
    need = max(MIN_CORRESPONDENCES, int(conf["min_inliers"]))
    if len(qi) < need:
        return None, f"too few 2D-3D correspondences: {len(qi)} (a pose needs {need})"
    scale = feature_scale((camera.width, camera.height), index.conf["features"].get("resize_max"))
    p2 = to_colmap(qkpts[qi], scale)
    p3 = np.ascontiguousarray(p3, np.float64)
    focals = [camera.f]
    if camera.source == "prior" and conf["focal_search"]:
        focals = [camera.f * s for s in FOCAL_STEPS]
    best, best_f = None, camera.f
    for f in focals:
        check_deadline("the pose's next focal length")  # a request out of time stops between PnP runs
        res = _pnp(p2, p3, camera.K(f), conf)
        if res is not None and (best is None or (res[0].sum(), -res[3]) > (best[0].sum(), -best[3])):
            best, best_f = res, f
    if best is None or best[0].sum() < int(conf["min_inliers"]):
        got = 0 if best is None else int(best[0].sum())
        return None, (
            f"no reliable pose: {got} PnP inliers of {len(qi)} correspondences (a pose needs "
            f"{int(conf['min_inliers'])}; the scene may be degenerate or the retrieved images wrong)"
        )
    if len(focals) > 1:
        best, best_f = _refine_focal(p2, p3, camera, best, best_f, conf)
    mask, R, t, err = best
    used = (
        camera
        if len(focals) == 1
        else Intrinsics(best_f, camera.cx, camera.cy, camera.width, camera.height, "estimated")
    )
    images = list(dict.fromkeys(src[mask].tolist()))
    return Pose(R, t, int(mask.sum()), len(qi), used, err, images), None


def _refine_focal(p2, p3, camera: Intrinsics, best, f, conf):
    """The pose and focal length refined together on best's inliers (robust least squares over rotation,
    translation and log focal), then the inliers again at the threshold."""
    from scipy.optimize import least_squares

    mask, R, t, _ = best
    a, b = p3[mask], p2[mask]
    c = np.array([camera.cx, camera.cy])

    def residuals(x):
        return (_project(a, cv2.Rodrigues(x[:3])[0], x[3:6], np.exp(x[6]), c)[0] - b).ravel()

    x0 = np.concatenate([cv2.Rodrigues(R)[0].ravel(), t, [np.log(f)]])
    fit = least_squares(residuals, x0, loss="huber", f_scale=float(conf["threshold_px"]) / 2, max_nfev=200)
    f1 = float(np.exp(fit.x[6]))
    refined = _consensus(p2, p3, cv2.Rodrigues(fit.x[:3])[0], fit.x[3:6], f1, c, conf)
    if refined[0].sum() < mask.sum() * 0.9:  # the refinement lost the consensus: keep RANSAC's answer
        return best, f
    return refined, f1
