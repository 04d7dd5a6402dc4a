"""The `@UTM_east@UTM_north@zone_number@zone_letter@lat@lon@pano_id@tile@heading@pitch@roll@height@timestamp@note@.jpg`
file naming of the public VPR benchmarks (deep-visual-geo-localization-benchmark, VPR-datasets-downloader),
as a plain folder of such files or as a benchmark root with `images/{train,val,test}/{database,queries}`.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import DatasetError
from .base import Dataset, GeoImage, make_image
from .exif import list_images

FIELDS = (
    "utm_east",
    "utm_north",
    "zone_number",
    "zone_letter",
    "lat",
    "lon",
    "pano_id",
    "tile_num",
    "heading",
    "pitch",
    "roll",
    "height",
    "timestamp",
    "note",
)
SPLITS = ("test", "val", "train")
DB_DIRS, Q_DIRS = ("database",), ("queries", "query")


def format_name(
    east: float,
    north: float,
    zone_number: int,
    zone_letter: str,
    lat: float,
    lon: float,
    pano_id: str = "",
    heading: float | None = None,
    timestamp: str = "",
    note: str = "",
    ext: str = ".jpg",
) -> str:
    """The benchmark file name for one image (empty fields stay empty)."""
    values = [
        f"{east:.2f}",
        f"{north:.2f}",
        str(zone_number),
        zone_letter,
        f"{lat:.7f}",
        f"{lon:.7f}",
        pano_id,
        "",
        "" if heading is None else f"{heading:.1f}",
        "",
        "",
        "",
        timestamp,
        note,
    ]
    return "@" + "@".join(values) + "@" + ext


def parse_name(path: Path) -> GeoImage:
    """The record encoded in a benchmark file name; a malformed name raises DatasetError naming the field."""
    parts = path.name.split("@")
    if len(parts) < 7 or parts[0] != "":
        raise DatasetError(f"{path}: not a '@UTM_east@UTM_north@zone@letter@lat@lon@...' file name")
    values = dict(zip(FIELDS, parts[1:-1]))

    def num(key):
        text = values.get(key, "")
        if text == "":
            return None
        try:
            return float(text)
        except ValueError:
            raise DatasetError(f"{path}: field {key!r} is not a number: {text!r}") from None

    zone = None
    if values.get("zone_number"):
        zone = f"{int(num('zone_number'))}{values.get('zone_letter', '')}"
    east, north, lat, lon = num("utm_east"), num("utm_north"), num("lat"), num("lon")
    if east is None and lat is None:
        raise DatasetError(f"{path}: file name has neither UTM nor lat/lon")
    return make_image(
        path,
        easting=east,
        northing=north,
        zone=zone,
        lat=lat,
        lon=lon,
        heading=num("heading"),
        timestamp=values.get("timestamp") or None,
    )


def _is_named(files: list[Path]) -> bool:
    return bool(files) and all(f.name.startswith("@") and f.name.count("@") >= 7 for f in files[:20])


def _split_dir(path: Path, split: str | None) -> Path | None:
    """The folder holding database/ and queries/ for a benchmark root, images/ folder or split folder."""
    candidates = [path]
    for base in (path / "images", path):
        candidates += [base / s for s in ((split,) if split else SPLITS)]
    for c in candidates:
        if any((c / d).is_dir() for d in DB_DIRS):
            return c
    return None


def _sub(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_dir()), None)


def detect(path: Path) -> bool:
    if not path.is_dir():
        return False
    split_dir = _split_dir(path, None)
    if split_dir is not None:
        return _is_named(list_images(_sub(split_dir, DB_DIRS)))
    return _is_named(list_images(path, recursive=False))


def read(path: Path, split: str | None = None, **_) -> Dataset:
    """A benchmark root (database + queries of one split, default the first of test/val/train) or a folder."""
    split_dir = _split_dir(path, split)
    if split_dir is None:
        if split:
            raise DatasetError(f"{path}: no images/{split}/database folder")
        files = list_images(path, recursive=False)
        if not _is_named(files):
            raise DatasetError(f"{path}: no '@UTM...@.jpg' images found")
        return Dataset(path.name, "utm-names", path, [parse_name(f) for f in files])
    db_files = list_images(_sub(split_dir, DB_DIRS))
    q_dir = _sub(split_dir, Q_DIRS)
    q_files = list_images(q_dir) if q_dir else []
    if not db_files:
        raise DatasetError(f"{split_dir / 'database'}: no images")
    name = path.name if split_dir == path else f"{path.name}/{split_dir.relative_to(path)}"
    return Dataset(
        name, "benchmark", path, [parse_name(f) for f in db_files], [parse_name(f) for f in q_files]
    )
