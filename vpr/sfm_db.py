"""The COLMAP database `vpr sfm` maps from (pycolmap): its photos grouped into cameras by what their EXIF
says of the camera that took them, vpr's keypoints, the pairs' tentative matches."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import DatasetError
from .pose import exif_focal_px


def camera_key(path: Path, size: tuple[int, int]) -> tuple | None:
    """What identifies the camera that took a photo: its EXIF body (make, model) and focal length (mm and
    35 mm equivalent) with the photo's upright size; photos with the same key share a camera in the
    model. None (a camera of its own) when EXIF gives no focal length. The body may be missing (Lund's
    phone wrote none): photos of two cameras alike in focal length, equivalent and size share one."""
    from PIL import ExifTags, Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(ExifTags.IFD.Exif)  # the lens setting; the body is in IFD0
    except Exception:  # noqa: BLE001 - no EXIF, or one PIL cannot parse: a camera of its own
        return None
    body = tuple(
        str(exif.get(t, "")).strip().strip("\x00") for t in (ExifTags.Base.Make, ExifTags.Base.Model)
    )
    lens = (ExifTags.Base.FocalLength, ExifTags.Base.FocalLengthIn35mmFilm)
    focal = tuple(float(sub[t]) if sub.get(t) else 0.0 for t in lens)
    if not any(focal):
        return None
    return (*body, *focal, *size)


def camera_groups(keys: list) -> list[list[int]]:
    """Indices of photos that share a camera (camera_key equal and not None), in first-seen order; a photo
    whose key is None is a group of its own."""
    groups: dict = {}
    for i, key in enumerate(keys):
        groups.setdefault(("own", i) if key is None else key, []).append(i)
    return list(groups.values())


def write_database(
    pycolmap, db_path, root, names, paths, feats, pairs, matches, max_side, min_matches
) -> tuple[int, np.ndarray]:
    """A COLMAP database of the photos, upright as vpr decodes them: a camera per group of photos taken
    with one camera and setting (camera_groups; the photos of one phone down a street share it, which
    keeps a forward walk's focal length from drifting photo by photo), its focal length the EXIF one
    (vpr's reading of it: the 35 mm equivalent first) or COLMAP's prior; their keypoints and the pairs'
    matches. Returns the pairs written and each photo's EXIF focal length in pixels (NaN: none)."""
    from .colmap import feature_scale, to_colmap

    pycolmap.set_random_seed(0)
    pycolmap.Database.open(str(db_path)).close()
    sizes = [photo_size(p) for p in paths]
    for group in camera_groups([camera_key(p, s) for p, s in zip(paths, sizes)]):
        mode = pycolmap.CameraMode.SINGLE if len(group) > 1 else pycolmap.CameraMode.PER_IMAGE
        pycolmap.import_images(str(db_path), str(root), mode, image_names=[names[i] for i in group])
    db = pycolmap.Database.open(str(db_path))
    try:
        ids, exif_px = {}, np.full(len(names), np.nan)
        for k, (name, path, f, size) in enumerate(zip(names, paths, feats, sizes)):
            image = db.read_image_with_name(name)
            camera = db.read_camera(image.camera_id)
            exif = exif_focal_px(path, *size)
            exif_px[k] = np.nan if exif is None else exif
            if (camera.width, camera.height) != size or exif is not None:
                # EXIF-rotated: vpr sees the photo upright; the lens's focal length is the prior
                camera.width, camera.height = size
                focal = camera.params[0] if exif is None else exif
                camera.params = [focal, size[0] / 2, size[1] / 2, *camera.params[3:]]
                camera.has_prior_focal_length = exif is not None or camera.has_prior_focal_length
                db.update_camera(camera)
            db.write_keypoints(
                image.image_id, to_colmap(f.kpts, feature_scale(size, max_side)).astype(np.float32)
            )
            ids[name] = image.image_id
        kept = 0
        for (i, j), m in zip(pairs, matches):
            if len(m) >= min_matches:
                db.write_matches(ids[names[i]], ids[names[j]], m.astype(np.uint32))
                kept += 1
        return kept, exif_px
    finally:
        db.close()


def photo_size(path: Path) -> tuple[int, int]:
    """(width, height) of a photo as vpr decodes it: upright, after its EXIF orientation (OpenCV's); from
    its header only."""
    from PIL import ExifTags, Image

    try:
        with Image.open(path) as im:
            (w, h), orientation = im.size, im.getexif().get(ExifTags.Base.Orientation)
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable image ({exc})") from None
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


@contextmanager
def quiet_glog(pycolmap, level: int = 2):
    """COLMAP logs every step (and warns of each partial model it discards) through glog on stderr; only
    its errors (level 2) stay on while it runs, vpr's log says what came out. The mapping runs at level 3
    (fatal only): its "errors" are outcomes ("Failed to create any sparse model", "Global mapping
    failed"), which vpr reports itself, attempt by attempt."""
    logging = getattr(pycolmap, "logging", None)
    if logging is None:
        yield
        return
    before, logging.minloglevel = logging.minloglevel, level
    try:
        yield
    finally:
        logging.minloglevel = before
