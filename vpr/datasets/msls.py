"""Mapillary SLS city folders: `{database,query}/postprocessed.csv` (easting, northing), `raw.csv` (lat, lon)."""

from __future__ import annotations

import csv
from pathlib import Path

from ..errors import DatasetError
from .base import Dataset, make_image

PARTS = {"database": "db", "query": "q"}


def detect(path: Path) -> bool:
    return path.is_dir() and any(
        (path / p / f).is_file() for p in PARTS for f in ("postprocessed.csv", "raw.csv")
    )


def _rows(path: Path) -> dict[str, dict]:
    if not path.is_file():
        return {}
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if "key" not in (reader.fieldnames or []):
                raise DatasetError(f"{path}: line 1: no 'key' column (header: {reader.fieldnames})")
            return {row["key"]: row for row in reader}
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from None


def _num(row: dict, key: str, where: str) -> float | None:
    text = (row or {}).get(key)
    if text in (None, ""):
        return None
    try:
        return float(text)
    except ValueError:
        raise DatasetError(f"{where}: field {key!r} is not a number: {text!r}") from None


def _part(folder: Path) -> list:
    post, raw = _rows(folder / "postprocessed.csv"), _rows(folder / "raw.csv")
    out = []
    for key in post or raw:
        p, r = post.get(key, {}), raw.get(key, {})
        where = f"{folder}/{'postprocessed' if p else 'raw'}.csv: key {key}"
        lat, lon = _num(r, "lat", where), _num(r, "lon", where)
        east, north = _num(p, "easting", where), _num(p, "northing", where)
        if lat is None and east is None:
            raise DatasetError(f"{where}: no easting/northing nor lat/lon")
        out.append(
            make_image(
                folder / "images" / f"{key}.jpg",
                lat=lat,
                lon=lon,
                easting=east,
                northing=north,
                heading=_num(r, "ca", where),
                timestamp=r.get("captured_at") or None,
            )
        )
    return out


def read(path: Path, **_) -> Dataset:
    db, q = _part(path / "database"), _part(path / "query")
    if not db:
        raise DatasetError(f"{path}: MSLS city folder has no database rows")
    return Dataset(path.name, "msls", path, db, q)
