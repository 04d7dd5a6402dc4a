"""COLMAP models as plain arrays, and the conventions between vpr's features and COLMAP's.

pycolmap is optional (the `sfm` extra): reading a model and running the mapper need it, answering a pose
query does not (the index keeps what it read as arrays, vpr.index.scene). Coordinates: vpr's keypoints are
OpenCV's (the centre of the top-left pixel is 0, 0) in the image resized by the extractor; COLMAP's are in
the full image with that centre at 0.5, 0.5 (`to_colmap`, `from_colmap`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError

INSTALL = "pip install pycolmap (or pip install -e '.[sfm]')"


def require_pycolmap(what: str):
    """The pycolmap module, or a one-line ConfigError saying what needs it and how to install it."""
    try:
        import pycolmap
    except ImportError:
        raise ConfigError(
            f"{what} needs pycolmap (COLMAP's Python bindings), which is not installed: {INSTALL}"
        )
    return pycolmap


def camera_centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The centre [3] of a camera whose world-to-camera transform is x = R X + t."""
    return -np.asarray(R).T @ np.asarray(t)


def to_colmap(xy: np.ndarray, scale: float) -> np.ndarray:
    """vpr keypoints [N, 2] (resized image, OpenCV convention) as COLMAP's (full image)."""
    return (np.asarray(xy, np.float64)[:, :2] + 0.5) * scale


def feature_scale(size: tuple[int, int], max_side: int | None) -> float:
    """Full-image pixels per pixel of the image the extractor saw (vpr.images.resize_max_side)."""
    w, h = size
    if not max_side or max(w, h) <= max_side:
        return 1.0
    return w / max(1, round(w * max_side / max(w, h)))


def from_colmap(xy: np.ndarray, scale: float) -> np.ndarray:
    return np.asarray(xy, np.float64)[:, :2] / scale - 0.5


@dataclass
class ModelImage:
    """One registered image of a model: its world-to-camera rotation [3, 3] and translation [3], its pinhole
    intrinsics (f, cx, cy in the full image's pixels, COLMAP's convention; radial distortion left out) and
    size, and its observations: 2D points [M, 2] with the index of their 3D point in the model's points."""

    name: str
    R: np.ndarray
    t: np.ndarray
    camera: np.ndarray  # [f, cx, cy, width, height]
    xy: np.ndarray
    point: np.ndarray  # [M] int64 into SceneModel.points

    @property
    def centre(self) -> np.ndarray:
        return camera_centre(self.R, self.t)


@dataclass
class SceneModel:
    images: dict[str, ModelImage]
    points: np.ndarray  # [P, 3] float64
    source: str

    def extent(self) -> float:
        """The scene's size: the diagonal of the box holding the middle 90% of its points per axis."""
        if len(self.points) < 2:
            return 0.0
        lo, hi = np.percentile(self.points, [5, 95], axis=0)
        return float(np.linalg.norm(hi - lo))


def pinhole(camera) -> np.ndarray:
    """[f, cx, cy, width, height] of a pycolmap camera (the mean focal length of a two-focal model)."""
    f = np.mean([camera.params[i] for i in camera.focal_length_idxs()])
    cx, cy = (camera.params[i] for i in camera.principal_point_idxs())
    return np.array([f, cx, cy, camera.width, camera.height], np.float64)


def read_model(path: Path) -> SceneModel:
    """A COLMAP sparse model (a folder of cameras/images/points3D, .bin or .txt) as arrays; a one-line
    error when it is not one."""
    pycolmap = require_pycolmap("reading a COLMAP model")
    path = Path(path)
    if not path.is_dir():
        raise ConfigError(f"{path}: no such folder (a COLMAP sparse model: cameras, images, points3D)")
    names = {p.name for p in path.iterdir()}
    if not any(f"images{ext}" in names for ext in (".bin", ".txt")):
        inner = sorted(p for p in path.iterdir() if p.is_dir() and any(p.glob("images.*")))
        if inner:
            raise ConfigError(f"{path}: not a model, but it holds {len(inner)}: pass {inner[0]}")
        raise ConfigError(f"{path}: not a COLMAP model (no images.bin or images.txt)")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # noqa: BLE001 - a broken model file: its reader's message, on one line
        raise ConfigError(f"{path}: cannot read the COLMAP model: {str(exc).splitlines()[0]}") from None
    ids = list(rec.points3D.keys())
    row = {pid: i for i, pid in enumerate(ids)}
    points = np.array([rec.points3D[p].xyz for p in ids], np.float64).reshape(-1, 3)
    images = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        obs = [(p.xy, row[p.point3D_id]) for p in image.points2D if p.has_point3D()]
        xy = np.array([o[0] for o in obs], np.float64).reshape(-1, 2)
        images[image.name] = ModelImage(
            image.name,
            np.asarray(pose.rotation.matrix(), np.float64),
            np.asarray(pose.translation, np.float64),
            pinhole(rec.cameras[image.camera_id]),
            xy,
            np.array([o[1] for o in obs], np.int64),
        )
    return SceneModel(images, points, str(path.resolve()))


def quaternion(R: np.ndarray) -> np.ndarray:
    """The unit quaternion [w, x, y, z] (COLMAP's order, w >= 0) of a rotation matrix."""
    R = np.asarray(R, np.float64)
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def rotation_error_deg(R0: np.ndarray, R1: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two rotation matrices."""
    c = (np.trace(np.asarray(R0).T @ np.asarray(R1)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def write_text_model(folder: Path, cameras: list, images: list, points: np.ndarray | None = None) -> None:
    """A COLMAP text model without pycolmap: cameras [(f, cx, cy, w, h)] as PINHOLE, images [(name,
    camera index, R, t, observations [(x, y, point index)])], points [P, 3]; for generated scenes."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for i, (f, cx, cy, w, h) in enumerate(cameras, 1):
        lines.append(f"{i} PINHOLE {int(w)} {int(h)} {f:.6f} {f:.6f} {cx:.6f} {cy:.6f}")
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    tracks: dict[int, list] = {}
    lines = [
        "# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME / POINTS2D[] as (X, Y, POINT3D_ID)"
    ]
    for i, (name, cam, R, t, obs) in enumerate(images, 1):
        q = quaternion(R)
        lines.append(" ".join([str(i), *(f"{v:.12g}" for v in (*q, *t)), str(cam + 1), name]))
        lines.append(" ".join(f"{x:.3f} {y:.3f} {p + 1}" for x, y, p in obs))
        for k, (_, _, p) in enumerate(obs):
            tracks.setdefault(int(p), []).append((i, k))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for p, xyz in enumerate(np.zeros((0, 3)) if points is None else points):
        track = " ".join(f"{i} {k}" for i, k in tracks.get(p, []))
        lines.append(f"{p + 1} {xyz[0]:.12g} {xyz[1]:.12g} {xyz[2]:.12g} 128 128 128 0 {track}")
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")
