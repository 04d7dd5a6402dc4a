"""CSV manifests: `path,lat,lon[,heading,timestamp]`, `path,utm_east,utm_north,utm_zone`, or `path,place`.

Optional columns: `heading`, `timestamp`, `place` (a place label, for sets without GPS) and `role`
(`database`/`db` or `query`/`queries`; without it every row is a database image).
"""

from __future__ import annotations

import csv
from pathlib import Path

from ..errors import DatasetError
from .base import Dataset, make_image

_ROLES = {"database": "db", "db": "db", "reference": "db", "ref": "db", "query": "q", "queries": "q"}
_POSITION_SETS = (("lat", "lon"), ("utm_east", "utm_north", "utm_zone"), ("place",))


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in (".csv", ".txt")


def _float(value: str, where: str, column: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise DatasetError(f"{where}: field {column!r} is not a number: {value!r}") from None


def _row_image(row: dict, where: str, base: Path):
    if not row.get("path"):
        raise DatasetError(f"{where}: empty 'path' field")
    fields: dict = {"place": row.get("place") or None}
    if row.get("lat") not in (None, "") and row.get("lon") not in (None, ""):
        fields["lat"], fields["lon"] = _float(row["lat"], where, "lat"), _float(row["lon"], where, "lon")
        if not (-90 <= fields["lat"] <= 90 and -180 <= fields["lon"] <= 180):
            raise DatasetError(f"{where}: lat/lon out of range: {fields['lat']}, {fields['lon']}")
    elif row.get("utm_east") not in (None, ""):
        fields["easting"] = _float(row["utm_east"], where, "utm_east")
        fields["northing"] = _float(row.get("utm_north", ""), where, "utm_north")
        fields["zone"] = row.get("utm_zone") or None
    elif fields["place"] is None:
        raise DatasetError(f"{where}: row has no position (lat/lon or utm_east/utm_north) and no place")
    if row.get("heading"):
        fields["heading"] = _float(row["heading"], where, "heading")
    fields["timestamp"] = row.get("timestamp") or None
    path = Path(row["path"])
    try:
        return make_image(path if path.is_absolute() else base / path, **fields)
    except DatasetError as exc:
        raise DatasetError(f"{where}: {exc}") from None


def read(path: Path, place_tolerance: int = 0, **_) -> Dataset:
    """Read a manifest; paths are relative to the manifest's folder."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read manifest: {exc}") from None
    reader = csv.DictReader(text.splitlines())
    columns = [c.strip() for c in (reader.fieldnames or [])]
    reader.fieldnames = columns
    if "path" not in columns or not any(all(c in columns for c in s) for s in _POSITION_SETS):
        raise DatasetError(
            f"{path}: line 1: header {columns} lacks required columns; expected 'path' and one of "
            + ", ".join("+".join(s) for s in _POSITION_SETS)
        )
    db, queries = [], []
    for lineno, row in enumerate(reader, start=2):
        where = f"{path}: line {lineno}"
        if None in row:
            raise DatasetError(f"{where}: more fields than the header has columns")
        role = _ROLES.get((row.get("role") or "database").strip().lower())
        if role is None:
            raise DatasetError(f"{where}: field 'role' must be database or query, not {row.get('role')!r}")
        (db if role == "db" else queries).append(_row_image(row, where, path.parent))
    if not db:
        raise DatasetError(f"{path}: manifest has no database rows")
    return Dataset(path.stem, "csv", path.parent, db, queries, place_tolerance=place_tolerance)


COLUMNS = ("path", "lat", "lon", "utm_east", "utm_north", "utm_zone", "heading", "timestamp", "place", "role")


def write(dataset: Dataset, out: Path) -> Path:
    """dataset as a manifest this reader reads back (paths relative to the manifest's folder, as typed:
    symlinks are kept, so the manifest moves with its images; a role per row), atomically."""
    import io
    import os

    def cell(v):
        return "" if v is None else v

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for role, images in (("database", dataset.database), ("query", dataset.queries)):
        for im in images:
            fields = (im.lat, im.lon, im.easting, im.northing, im.zone, im.heading, im.timestamp, im.place)
            rel = os.path.relpath(os.path.abspath(im.path), os.path.abspath(out.parent))
            w.writerow([Path(rel).as_posix(), *map(cell, fields), role])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(buf.getvalue())
    tmp.replace(out)
    return out
