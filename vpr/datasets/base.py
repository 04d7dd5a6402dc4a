"""The geotagged image record, a dataset of database + query images, and ground truth by distance."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import geo

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")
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


def coords(images: list[GeoImage]) -> dict[str, object]:
    """Column arrays (lat, lon, east, north, zones) of a list of images; missing values are NaN."""
    def col(name):
        return np.array([np.nan if getattr(im, name) is None else getattr(im, name) for im in images], float)

    return {"lat": col("lat"), "lon": col("lon"), "east": col("easting"), "north": col("northing"),
            "zones": [im.zone for im in images]}


def _place_key(place: str) -> tuple[bool, float | str]:
    try:
        return True, float(place)
    except ValueError:
        return False, place


def positives_by_place(db: list[GeoImage], queries: list[GeoImage], tolerance: int = 0) -> list[np.ndarray]:
    """Positives by shared place label; numeric labels within +-tolerance also count (Nordland style)."""
    numeric = {}
    by_label: dict[str, list[int]] = {}
    for i, im in enumerate(db):
        by_label.setdefault(im.place, []).append(i)
        is_num, key = _place_key(im.place)
        if is_num:
            numeric[i] = key
    num_ids = np.array(list(numeric.keys()), np.int64)
    num_vals = np.array(list(numeric.values()), float)
    order = np.argsort(num_vals)
    num_ids, num_vals = num_ids[order], num_vals[order]
    out = []
    for q in queries:
        is_num, key = _place_key(q.place)
        if is_num and tolerance > 0:
            lo = np.searchsorted(num_vals, key - tolerance, side="left")
            hi = np.searchsorted(num_vals, key + tolerance, side="right")
            out.append(np.sort(num_ids[lo:hi]))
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
    return geo.radius_neighbours(xy[: len(db)], xy[len(db):], radius_m)


def ground_truth(dataset: Dataset, radius_m: float = DEFAULT_RADIUS_M) -> list[np.ndarray]:
    """Positives of each query: by position within radius_m, or by place label where there are no positions."""
    imgs = dataset.database + dataset.queries
    if imgs and all(im.has_position for im in imgs):
        return positives_by_radius(dataset.database, dataset.queries, radius_m)
    if dataset.has_places:
        return positives_by_place(dataset.database, dataset.queries, dataset.place_tolerance)
    raise ValueError(f"{dataset.name}: images have neither positions for every image nor place labels")
