"""Place-labelled folder pairs (Nordland, Gardens Point style): the same file name is the same place."""

from __future__ import annotations

import re
from pathlib import Path

from ..errors import DatasetError
from .base import Dataset, make_image
from .exif import list_images

# (database, query) folder names commonly used by place-labelled sets.
KNOWN_PAIRS = (
    ("database", "queries"),
    ("database", "query"),
    ("db", "query"),
    ("ref", "query"),
    ("reference", "query"),
    ("summer", "winter"),
    ("day", "night"),
    ("day_left", "night_right"),
)


def place_label(path: Path) -> str:
    """The place of an image: the number its file stem ends with ('images-00010' -> '10', '0007' -> '7'),
    else the whole stem."""
    m = re.search(r"(\d+)$", path.stem)
    return str(int(m.group(1))) if m else path.stem


def _pair(path: Path, db_dir: str | None, query_dir: str | None) -> tuple[Path, Path] | None:
    if db_dir and query_dir:
        return path / db_dir, path / query_dir
    return next(
        ((path / d, path / q) for d, q in KNOWN_PAIRS if (path / d).is_dir() and (path / q).is_dir()), None
    )


def detect(path: Path) -> bool:
    pair = _pair(path, None, None) if path.is_dir() else None
    if pair is None:
        return False
    names_db = {p.stem for p in list_images(pair[0])}
    names_q = {p.stem for p in list_images(pair[1])}
    return bool(names_db & names_q) and not any(n.startswith("@") for n in names_db)


def read(
    path: Path, db_dir: str | None = None, query_dir: str | None = None, place_tolerance: int = 0, **_
) -> Dataset:
    pair = _pair(path, db_dir, query_dir)
    if pair is None or not pair[0].is_dir() or not pair[1].is_dir():
        raise DatasetError(
            f"{path}: no database/query folder pair (known pairs: "
            + ", ".join(f"{d}/{q}" for d, q in KNOWN_PAIRS)
            + "; or pass db_dir/query_dir)"
        )
    db = [make_image(p, place=place_label(p)) for p in list_images(pair[0])]
    q = [make_image(p, place=place_label(p)) for p in list_images(pair[1])]
    if not db:
        raise DatasetError(f"{pair[0]}: no images")
    return Dataset(path.name, "places", path, db, q, place_tolerance=place_tolerance)
