"""A model-backed index (`vpr index --sfm MODEL`): each database image's camera pose and intrinsics from a
COLMAP model, and a 3D point for each of its keypoints the model observed, kept beside the version's local
features (`scene/`: poses, cameras, and xyz per keypoint, NaN where none) so pose queries (vpr.pose) read
arrays only, never pycolmap.

A keypoint gets the 3D point of the model's observation within `tolerance` pixels of it (feature pixels):
for a model `vpr sfm` built, with the same features, every triangulated keypoint coincides exactly; for a
model of other features (COLMAP's SIFT), only those close to one of its observations do, which the log and
the manifest count."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..colmap import SceneModel, camera_centre, feature_scale, from_colmap
from ..errors import ConfigError
from ..log import logger
from . import store

FOLDER = "scene"
TOLERANCE_PX = 1.5
CAMERA_MATCH = 0.005  # a query's EXIF focal length and aspect within 0.5% of a database photo's: one camera


@dataclass(frozen=True)
class ImageScene:
    """One image in the model: R (world to camera) [3, 3], t [3], camera [f, cx, cy, width, height] in the
    full image (COLMAP's pixel convention), xyz [N, 3] per keypoint (NaN: no 3D point), and the focal
    length its photo's EXIF gives, over its longer side (NaN: none), which tells a query taken with the
    same camera (vpr.pose.calibrated)."""

    R: np.ndarray
    t: np.ndarray
    camera: np.ndarray
    xyz: np.ndarray
    exif_focal: float = float("nan")

    @property
    def centre(self) -> np.ndarray:
        return camera_centre(self.R, self.t)

    def row(self) -> np.ndarray:
        """[R (9), t (3), camera (5)] as stored."""
        return np.concatenate([self.R.ravel(), self.t, self.camera])

    @classmethod
    def from_row(
        cls, row: np.ndarray, xyz: np.ndarray, exif_focal: float = float("nan")
    ) -> ImageScene | None:
        if not np.isfinite(row[0]):
            return None
        return cls(row[:9].reshape(3, 3), row[9:12], row[12:17], xyz, float(exif_focal))


ROW = 17


def by_name(model: SceneModel):
    """A lookup from an image path to the model image of the same relative name (the longest suffix)."""
    names = model.images

    def find(path: Path):
        parts = Path(path).resolve().parts
        for k in range(len(parts)):
            m = names.get("/".join(parts[k:]))
            if m is not None:
                return m
        return None

    return find


def model_about(folder: Path) -> dict:
    """What `vpr sfm` recorded beside a model (vpr.json: its preset, its geo frame, its health), {} for
    another tool's model."""
    import json

    try:
        about = json.loads((folder / "vpr.json").read_text())
    except (OSError, ValueError):
        return {}
    return about if isinstance(about, dict) else {}


def attach(
    model: SceneModel, paths: list[Path], kpts: list[np.ndarray], max_side: int | None, tolerance=TOLERANCE_PX
):
    """(ImageScene or None per image, what the manifest records): each image found in the model by name,
    its keypoints [N, 4] given their 3D points."""
    from scipy.spatial import cKDTree

    from ..pose import exif_focal_px

    find = by_name(model)
    out, found, with_point, total = [], 0, 0, 0
    for path, k in zip(paths, kpts):
        m = find(path)
        if m is None:
            out.append(None)
            continue
        found += 1
        w, h = int(m.camera[3]), int(m.camera[4])
        scale = feature_scale((w, h), max_side)
        xyz = np.full((len(k), 3), np.nan)
        if len(m.xy) and len(k):
            dist, j = cKDTree(from_colmap(m.xy, scale)).query(k[:, :2], distance_upper_bound=tolerance)
            hit = np.isfinite(dist)
            xyz[hit] = model.points[m.point[j[hit]]]
            with_point += int(hit.sum())
        total += len(k)
        exif = exif_focal_px(path, w, h)
        out.append(ImageScene(m.R, m.t, m.camera, xyz, np.nan if exif is None else exif / max(w, h)))
    if not found:
        raise ConfigError(
            f"{model.source}: none of the {len(paths)} database images is in the model (names are matched by "
            f"their path under the model's image folder, e.g. {next(iter(model.images), '?')})"
        )
    about = {
        "model": model.source,
        "images_in_model": found,
        "images": len(paths),
        "keypoints_with_3d": with_point,
        "keypoints": total,
        "tolerance_px": tolerance,
        "extent": round(model.extent(), 6),
    }
    recorded = model_about(Path(model.source))
    if recorded.get("geo") is not None:  # a geo-registered model (`vpr sfm` of geotagged photos)
        about["geo"] = recorded["geo"]  # {"frame": "enu", "zone", "origin": [E, N]}: poses in metres
    for problem in (recorded.get("health") or {}).get("problems", []):
        logger.warning("the scene model disagrees with its photos (vpr sfm's check): %s", problem)
    logger.info(
        "scene model %s: %d of %d database images posed, %d of their %d keypoints (%.0f%%) with a 3D point",
        model.source,
        found,
        len(paths),
        with_point,
        total,
        100 * with_point / max(total, 1),
    )
    if total and with_point < 0.05 * total:
        logger.warning(
            "few keypoints coincide with the model's observations: was it built with other features? "
            "`vpr sfm --preset P` builds a model from the features of an index of preset P"
        )
    return out, about


def write(folder: Path, scenes: list[ImageScene | None], counts: list[int]) -> None:
    """scene/poses.npy [N, 17] (NaN rows: not in the model), scene/exif_focal.npy [N] (NaN: none) and
    scene/xyz.npy (per keypoint, packed with the local features' offsets)."""
    rows, exif = np.full((len(scenes), ROW), np.nan), np.full(len(scenes), np.nan)
    xyz = []
    for i, (s, n) in enumerate(zip(scenes, counts)):
        if s is not None:
            rows[i], exif[i] = s.row(), s.exif_focal
        xyz.append(s.xyz if s is not None else np.full((n, 3), np.nan))
    store.save_array(folder / "poses.npy", rows)
    store.save_array(folder / "exif_focal.npy", exif)
    store.save_array(folder / "xyz.npy", np.concatenate(xyz) if xyz else np.zeros((0, 3)))


class SceneArrays:
    """The loaded scene/ of a version: what a pose query reads per database image."""

    def __init__(self, folder: Path, offsets: np.ndarray):
        self.rows = store.load_array(folder / "poses.npy")
        self.xyz = store.load_array(folder / "xyz.npy", mmap=True)
        exif = folder / "exif_focal.npy"  # absent in an index built before it: no calibrated queries
        self.exif_focal = store.load_array(exif) if exif.is_file() else np.full(len(self.rows), np.nan)
        self.offsets = offsets
        self.registered = int(np.isfinite(self.rows[:, 0]).sum())

    @classmethod
    def load(cls, folder: Path, offsets: np.ndarray) -> SceneArrays | None:
        return cls(folder, offsets) if (folder / "poses.npy").is_file() else None

    def __len__(self) -> int:
        return len(self.rows)

    def get(self, pos: int) -> ImageScene | None:
        """The image at pos in the model (None: not in it, or a live addition)."""
        if pos >= len(self.rows):
            return None
        a, b = self.offsets[pos], self.offsets[pos + 1]
        return ImageScene.from_row(self.rows[pos], np.asarray(self.xyz[a:b]), self.exif_focal[pos])

    def calibrated_focal(
        self, exif_focal: float, aspect: float, tolerance: float = CAMERA_MATCH
    ) -> float | None:
        """The model's focal length, over the longer side, of the database cameras whose photos' EXIF gives
        exif_focal (over the longer side) at the same aspect (longer over shorter side: a photo turned
        upright is the same camera) within tolerance (relative): a query taken with the same camera and
        setting gets the model's refined focal length, not the lens's nominal one (median over those
        images); None when no such image is in the model."""
        cams = self.rows[:, 12:17]
        long_side, short_side = np.maximum(cams[:, 3], cams[:, 4]), np.minimum(cams[:, 3], cams[:, 4])
        with np.errstate(invalid="ignore", divide="ignore"):
            same = (
                np.isfinite(self.rows[:, 0])
                & (np.abs(self.exif_focal / exif_focal - 1) < tolerance)
                & (np.abs(long_side / short_side / aspect - 1) < tolerance)
            )
        return float(np.median(cams[same, 0] / long_side[same])) if same.any() else None
