"""Place-labelled folder pairs (Nordland, Gardens Point style): the same file name is the same place."""

from __future__ import annotations

import re
from pathlib import Path

from ..errors import DatasetError
from ..log import logger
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
    names_db = [p.stem for p in list_images(pair[0])]
    return bool(names_db) and not any(n.startswith("@") for n in names_db)


def _prefix(stem: str) -> str:
    return re.sub(r"\d+$", "", stem)


def labelled(db: list[Path], queries: list[Path]) -> bool:
    """Whether file names say which database image a query shows: shared names, or the same naming with
    numbers (summer/images-00010 ~ winter/images-00010). db1.jpg and q1.jpg are not: other prefixes."""
    stems_db, stems_q = {p.stem for p in db}, {p.stem for p in queries}
    return bool(stems_db & stems_q) or bool({_prefix(s) for s in stems_db} & {_prefix(s) for s in stems_q})


def read(
    path: Path, db_dir: str | None = None, query_dir: str | None = None, place_tolerance: int = 0, **_
) -> Dataset:
    pair = _pair(path, db_dir, query_dir)
    if pair is None or not pair[0].is_dir() or not pair[1].is_dir():
        raise DatasetError(
            f"{path}: no database/query folder pair (known pairs: "
            + ", ".join(f"{d}/{q}" for d, q in KNOWN_PAIRS)
            + "; or pass --db-dir and --query-dir)"
        )
    db_files, q_files = list_images(pair[0]), list_images(pair[1])
    if not db_files:
        raise DatasetError(f"{pair[0]}: no images")
    if labelled(db_files, q_files):
        db = [make_image(p, place=place_label(p)) for p in db_files]
        q = [make_image(p, place=place_label(p)) for p in q_files]
    else:
        logger.warning(
            "%s: the file names of %s/ and %s/ do not say which images show the same place (e.g. %s, %s): "
            "read without place labels (queries find similar images; no recall can be computed)",
            path,
            pair[0].name,
            pair[1].name,
            db_files[0].name,
            q_files[0].name if q_files else "-",
        )
        db, q = [make_image(p) for p in db_files], [make_image(p) for p in q_files]
    return Dataset(path.name, "places", path, db, q, place_tolerance=place_tolerance)
