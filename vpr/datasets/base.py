"""The geotagged image record, a dataset of database + query images, and ground truth by distance."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import geo
from ..errors import DatasetError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff", ".heic", ".heif")
# photo formats vpr does not read: counted and named when a folder holds them, never dropped silently
UNSUPPORTED_EXTENSIONS = (
    ".gif",
    ".avif",
    ".jxl",
    ".dng",
    ".cr2",
    ".cr3",
    ".nef",
    ".arw",
    ".orf",
    ".raf",
    ".rw2",
)
DEFAULT_RADIUS_M = 25.0


@dataclass(frozen=True)
class GeoImage:
    """One geotagged image. Coordinates are optional for place-labelled sets."""

    path: Path
    lat: float | None = None
    lon: float | None = None
    easting: float | None = None
    northing: float | None = None
    zone: str | None = None
    heading: float | None = None
    timestamp: str | None = None
    place: str | None = None

    @classmethod
    def from_row(cls, r: dict) -> GeoImage:
        """The image of an index metadata row."""
        keys = ("lat", "lon", "easting", "northing", "zone", "heading", "timestamp", "place")
        return cls(Path(r["path"]), **{k: r.get(k) for k in keys})

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def has_position(self) -> bool:
        return self.lat is not None or self.easting is not None

    def completed(self) -> GeoImage:
        """Fill UTM from lat/lon (or lat/lon from UTM with a zone) so both are present where possible."""
        if self.lat is not None and self.lon is not None and self.easting is None:
            east, north, zone = geo.latlon_to_utm(self.lat, self.lon, self.zone)
            return replace(self, easting=east, northing=north, zone=zone)
        if self.lat is not None and self.lon is not None and not self.zone:
            return replace(self, zone=geo.zone_of(self.lat, self.lon))
        if self.easting is not None and self.lat is None and self.zone:
            lat, lon = geo.utm_to_latlon(self.easting, self.northing, self.zone)
            return replace(self, lat=lat, lon=lon)
        return self


def make_image(path: Path, **fields) -> GeoImage:
    """A completed GeoImage; NaN coordinates count as missing."""
    clean = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in fields.items()}
    return GeoImage(path=Path(path), **clean).completed()


@dataclass
class Dataset:
    """A database traverse and (optionally) queries, as read by one of the readers."""

    name: str
    format: str
    root: Path
    database: list[GeoImage]
    queries: list[GeoImage] = field(default_factory=list)
    place_tolerance: int = 0
    skipped: int = 0

    def __repr__(self) -> str:
        return f"< {self.name} ({self.format}) - #db: {len(self.database)}; #q: {len(self.queries)} >"

    @property
    def has_places(self) -> bool:
        imgs = self.database + self.queries
        return bool(imgs) and all(im.place is not None for im in imgs)

    def bbox(self) -> tuple[float, float, float, float] | None:
        """(min_lat, min_lon, max_lat, max_lon) of all images with a position."""
        pts = [(im.lat, im.lon) for im in self.database + self.queries if im.lat is not None]
        if not pts:
            return None
        arr = np.array(pts)
        return (*arr.min(0).tolist(), *arr.max(0).tolist())


def hold_out(dataset: Dataset, every: int, offset: int = 1) -> Dataset:
    """Every `every`-th image (from offset) of the database as a query, the others as the database: a
    query set that shares no image with the database (for sets without one, e.g. a single traverse)."""
    if every < 2:
        raise DatasetError(f"--every must be at least 2, not {every}")
    if not 0 <= offset < every:
        raise DatasetError(f"--offset must be in 0..{every - 1}, not {offset}")
    images = dataset.database
    if not any(im.has_position or im.place is not None for im in images):
        raise DatasetError(
            f"{dataset.name}: no image has a position or a place label: there is nothing to evaluate against"
        )
    queries = [im for i, im in enumerate(images) if i % every == offset]
    database = [im for i, im in enumerate(images) if i % every != offset]
    return Dataset(
        f"{dataset.name} (every {every})",
        dataset.format,
        dataset.root,
        database,
        queries,
        dataset.place_tolerance,
    )


def coords(images: list[GeoImage]) -> dict[str, object]:
    """Column arrays (lat, lon, east, north, zones) of a list of images; missing values are NaN."""

    def col(name):
        return np.array([np.nan if getattr(im, name) is None else getattr(im, name) for im in images], float)

    return {
        "lat": col("lat"),
        "lon": col("lon"),
        "east": col("easting"),
        "north": col("northing"),
        "zones": [im.zone for im in images],
    }


def _place_number(place: str) -> float | None:
    try:
        return float(place)
    except ValueError:
        return None


def positives_by_place(db: list[GeoImage], queries: list[GeoImage], tolerance: int = 0) -> list[np.ndarray]:
    """Positives by shared place label. With numeric labels, tolerance counts neighbouring places in the
    sorted list of database labels (so frames sampled every 10th, labelled 10, 20, ..., are +-1 apart)."""
    by_label: dict[str, list[int]] = {}
    for i, im in enumerate(db):
        by_label.setdefault(im.place, []).append(i)
    numbers = {lab: _place_number(lab) for lab in by_label}
    ordered = sorted((v, lab) for lab, v in numbers.items() if v is not None)
    values = np.array([v for v, _ in ordered], float)
    out = []
    for q in queries:
        key = _place_number(q.place)
        if tolerance > 0 and key is not None and len(values):
            pos = int(np.searchsorted(values, key))
            exact = pos < len(values) and values[pos] == key
            lo, hi = max(0, pos - tolerance), min(len(values), pos + tolerance + (1 if exact else 0))
            ids = [i for _, lab in ordered[lo:hi] for i in by_label[lab]]
            out.append(np.array(sorted(ids), np.int64))
        else:
            out.append(np.array(by_label.get(q.place, []), np.int64))
    return out


def positives_by_radius(db: list[GeoImage], queries: list[GeoImage], radius_m: float) -> list[np.ndarray]:
    """Database ids within radius_m of each query (metres, correct across UTM zones)."""
    both = db + queries
    if any(not im.has_position for im in both):
        raise ValueError("every image needs a position for radius ground truth")
    c = coords(both)
    xy = geo.metric_coords(c["lat"], c["lon"], c["east"], c["north"], c["zones"])
    return geo.radius_neighbours(xy[: len(db)], xy[len(db) :], radius_m)


def ground_truth(dataset: Dataset, radius_m: float = DEFAULT_RADIUS_M) -> list[np.ndarray]:
    """Positives of each query: by position within radius_m, or by place label where there are no positions."""
    imgs = dataset.database + dataset.queries
    if imgs and all(im.has_position for im in imgs):
        return positives_by_radius(dataset.database, dataset.queries, radius_m)
    if dataset.has_places:
        return positives_by_place(dataset.database, dataset.queries, dataset.place_tolerance)
    raise ValueError(f"{dataset.name}: images have neither positions for every image nor place labels")
