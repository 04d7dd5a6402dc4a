"""A folder of photos with EXIF GPS tags."""

from __future__ import annotations

import io
from pathlib import Path

from PIL import ExifTags, Image, UnidentifiedImageError

from ..errors import DatasetError
from ..images import open_header
from ..log import logger
from .base import IMAGE_EXTENSIONS, UNSUPPORTED_EXTENSIONS, Dataset, GeoImage, make_image

_GPS_IFD = 0x8825


def is_index_folder(path: Path) -> bool:
    """Whether a folder is a vpr index (its CURRENT file) or one of its versions: never dataset images.
    The one definition (`vpr.index.store.is_index` is this)."""
    path = Path(path)
    return (path / "CURRENT").is_file() or (path / "manifest.json").is_file() and (path / "vocab").is_dir()


def list_images(folder: Path, recursive: bool = True) -> list[Path]:
    """Image files below folder, sorted by path; the files of a vpr index inside it are not images of
    the dataset (an added photo's copy under INDEX/live/images/ would be read back as one)."""
    pattern = "**/*" if recursive else "*"
    found = [p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    indexes = {c.parent for c in folder.glob("**/CURRENT" if recursive else "CURRENT")} if found else set()
    indexes = {d for d in indexes if is_index_folder(d)}
    return sorted(p for p in found if not indexes.intersection(p.parents))


def warn_unsupported(folder: Path) -> None:
    """Name, with counts, the photo files below folder in a format vpr does not read (never dropped silently)."""
    counts: dict[str, int] = {}
    for p in folder.glob("**/*"):
        ext = p.suffix.lower()
        if ext in UNSUPPORTED_EXTENSIONS and p.is_file():
            counts[ext] = counts.get(ext, 0) + 1
    if counts:
        kinds = ", ".join(f"{n} {ext}" for ext, n in sorted(counts.items()))
        logger.warning("%s: skipped %s (formats vpr does not read; convert them to JPEG)", folder, kinds)


class GpsTagError(ValueError):
    """An image's EXIF GPS tags are present but not a position (a reference other than N/S or E/W)."""


def _dms(value, ref, tag: str, signs: tuple[str, str]) -> float:
    """Degrees from EXIF's (degrees, minutes, seconds) and its reference (signs: the positive and the
    negative one; a missing reference reads as the positive one, as most readers do)."""
    deg, minutes, seconds = (float(v) for v in value)
    out = deg + minutes / 60.0 + seconds / 3600.0
    if ref is not None:
        ref = (ref.decode("latin-1") if isinstance(ref, bytes) else str(ref)).strip("\x00 ").upper()
        if ref not in signs and ref != "":
            raise GpsTagError(f"EXIF {tag}Ref {ref[:8]!r} is neither {signs[0]} nor {signs[1]}")
    return -out if ref == signs[1] else out


def _gps(img: Image.Image) -> dict | None:
    """lat, lon, heading, timestamp from an opened image's EXIF, or None without GPS tags."""
    exif = img.getexif()
    gps = exif.get_ifd(_GPS_IFD) if exif else {}
    stamp = exif.get_ifd(ExifTags.IFD.Exif).get(ExifTags.Base.DateTimeOriginal) if exif else None
    tags = {ExifTags.GPSTAGS.get(k, k): v for k, v in gps.items()}
    if "GPSLatitude" not in tags or "GPSLongitude" not in tags:
        return None
    return {
        "lat": _dms(tags["GPSLatitude"], tags.get("GPSLatitudeRef"), "GPSLatitude", ("N", "S")),
        "lon": _dms(tags["GPSLongitude"], tags.get("GPSLongitudeRef"), "GPSLongitude", ("E", "W")),
        "heading": float(tags["GPSImgDirection"]) if "GPSImgDirection" in tags else None,
        "timestamp": str(stamp) if stamp else None,
    }


def read_exif_gps(path: Path) -> GeoImage | None:
    """The image's EXIF GPS position (and heading/time), or None when it has no GPS tags."""
    with open_header(path) as img:
        fields = _gps(img)
    return None if fields is None else make_image(path, **fields)


def gps_from_bytes(data: bytes) -> tuple[float, float] | None:
    """(lat, lon) from the EXIF of encoded image bytes, or None (no GPS, or unreadable EXIF)."""
    try:
        with open_header(io.BytesIO(data)) as img:
            fields = _gps(img)
    except GpsTagError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, ZeroDivisionError, TypeError):
        return None
    return None if fields is None else (fields["lat"], fields["lon"])


def detect(path: Path) -> bool:
    return path.is_dir() and bool(list_images(path))


def read(path: Path, **_) -> Dataset:
    """Every photo in the folder (recursively) that carries GPS, the others counted and skipped; a folder
    in which no photo carries GPS is read without positions (retrieval only: similar images, no estimate)."""
    files = list_images(path)
    warn_unsupported(path)
    if not files:
        raise DatasetError(f"{path}: no images found (looked for {', '.join(IMAGE_EXTENSIONS)})")
    images, no_gps, unreadable, bad_gps = [], [], [], []
    for f in files:
        try:
            rec = read_exif_gps(f)
        except GpsTagError as exc:
            bad_gps.append(f"{f.name}: {exc}")
            continue
        except (UnidentifiedImageError, OSError, ValueError, ZeroDivisionError, TypeError):
            unreadable.append(f.name)
            continue
        (images.append(rec) if rec else no_gps.append(f))
    if unreadable:
        logger.warning(
            "%s: skipped %d files that are not readable images: %s",
            path,
            len(unreadable),
            ", ".join(unreadable[:5]),
        )
    if bad_gps:
        logger.warning(
            "%s: skipped %d images whose EXIF GPS is not a position (e.g. %s); give their positions in a "
            "CSV manifest",
            path,
            len(bad_gps),
            bad_gps[0],
        )
    if not images:
        logger.warning(
            "%s: none of the %d images has EXIF GPS tags: reading them without positions (queries find "
            "similar images, no position estimate); to localise, give positions in a CSV manifest "
            "(path,lat,lon; see `vpr dataset --help`)",
            path,
            len(no_gps),
        )
        return Dataset(path.name, "exif", path, [make_image(f) for f in no_gps], [], skipped=len(unreadable))
    if no_gps:
        logger.warning(
            "%s: skipped %d of %d images without EXIF GPS (e.g. %s)",
            path,
            len(no_gps),
            len(files),
            ", ".join(f.name for f in no_gps[:3]),
        )
    return Dataset(path.name, "exif", path, images, [], skipped=len(no_gps) + len(unreadable))
