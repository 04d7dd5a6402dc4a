"""Geodesy: WGS84 <-> UTM with pyproj, metric distances and radius search that is correct across zones."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer
from scipy.spatial import cKDTree

from .errors import DatasetError

_ZONE_LETTERS = "CDEFGHJKLMNPQRSTUVWX"
_ECEF = CRS.from_epsg(4978)
_WGS84 = CRS.from_epsg(4326)


def zone_of(lat: float, lon: float) -> str:
    """UTM zone label such as '33U' for a WGS84 position (Norway/Svalbard exceptions included)."""
    if not (-80.0 <= lat <= 84.0):
        raise DatasetError(f"latitude {lat} is outside the UTM range [-80, 84]")
    number = int((lon + 180.0) // 6.0) % 60 + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        number = 32
    if lat >= 72.0 and 0.0 <= lon < 42.0:
        number = 31 if lon < 9 else 33 if lon < 21 else 35 if lon < 33 else 37
    letter = _ZONE_LETTERS[min(int((lat + 80.0) // 8.0), len(_ZONE_LETTERS) - 1)]
    return f"{number}{letter}"


def parse_zone(zone: str | int) -> tuple[int, bool]:
    """(zone number, northern hemisphere?) from '33U', '33', 33 or '33N'."""
    text = str(zone).strip().upper()
    digits = "".join(ch for ch in text if ch.isdigit())
    letter = text[len(digits) :]
    if not digits or not 1 <= int(digits) <= 60 or len(letter) > 1:
        raise DatasetError(f"invalid UTM zone {zone!r} (expected e.g. '33U' or '33')")
    # A bare number means the northern hemisphere; 'S' alone is ambiguous, MGRS letters < 'N' are south.
    north = not letter or letter >= "N"
    return int(digits), north


@lru_cache(maxsize=128)
def _utm_transformer(number: int, north: bool, inverse: bool) -> Transformer:
    utm = CRS.from_dict({"proj": "utm", "zone": number, "south": not north, "ellps": "WGS84"})
    src, dst = (utm, _WGS84) if inverse else (_WGS84, utm)
    return Transformer.from_crs(src, dst, always_xy=True)


def latlon_to_utm(lat: float, lon: float, zone: str | None = None) -> tuple[float, float, str]:
    """(easting, northing, zone) in metres; the zone is derived from the position unless given."""
    zone = zone or zone_of(lat, lon)
    number, north = parse_zone(zone)
    east, north_m = _utm_transformer(number, north, False).transform(lon, lat)
    return float(east), float(north_m), zone


def utm_to_latlon(east: float, north: float, zone: str) -> tuple[float, float]:
    """(lat, lon) of a UTM position."""
    number, is_north = parse_zone(zone)
    lon, lat = _utm_transformer(number, is_north, True).transform(east, north)
    return float(lat), float(lon)


def enu_position(frame: dict, xyz) -> dict:
    """A point of a geo-registered model (metres east, north, up of the frame's UTM origin) as
    {"east_m", "north_m", "up_m", "lat", "lon"}."""
    e0, n0 = frame["origin"]
    east, north, up = (float(v) for v in xyz)
    lat, lon = utm_to_latlon(e0 + east, n0 + north, frame["zone"])
    return {
        "east_m": round(east, 3),
        "north_m": round(north, 3),
        "up_m": round(up, 3),
        "lat": round(lat, 7),
        "lon": round(lon, 7),
    }


def latlon_to_ecef(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """[N, 3] earth-centred coordinates in metres; chord length equals ground distance to < 1 mm at 1 km."""
    tr = Transformer.from_crs(_WGS84.to_3d(), _ECEF, always_xy=True)
    x, y, z = tr.transform(np.asarray(lon, float), np.asarray(lat, float), np.zeros(len(lat)))
    return np.stack([x, y, z], axis=1)


EARTH_RADIUS_M = 6371008.8  # mean Earth radius


def mean_latlon(lat, lon, w=None) -> tuple[float, float]:
    """The (weighted) mean of positions on the sphere: the normalised mean of their unit vectors, so it
    is right across the antimeridian (179.9 and -179.9 average to 180, not 0) and near a pole."""
    la, lo = np.radians(np.asarray(lat, float)), np.radians(np.asarray(lon, float))
    w = np.ones_like(la) if w is None else np.asarray(w, float)
    v = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], 1)
    x, y, z = (v * w[:, None]).sum(0)
    out_lon = math.degrees(math.atan2(y, x)) if math.hypot(x, y) > 1e-15 else float(np.degrees(lo[0]))
    return math.degrees(math.atan2(z, math.hypot(x, y))), out_lon


def haversine_m(lat0, lon0, lat1, lon1) -> np.ndarray:
    """Great-circle distance in metres (vectorised)."""
    r = EARTH_RADIUS_M
    p0, p1 = np.radians(lat0), np.radians(lat1)
    dlat, dlon = p1 - p0, np.radians(np.asarray(lon1) - np.asarray(lon0))
    a = np.sin(dlat / 2) ** 2 + np.cos(p0) * np.cos(p1) * np.sin(dlon / 2) ** 2
    return 2 * r * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


def metric_coords(lat, lon, east, north, zones) -> np.ndarray:
    """Coordinates in metres in which Euclidean distance is ground distance, for one point set.

    Within one UTM zone (or with UTM but no zone, as in the Pittsburgh .mat files) this is plain
    (easting, northing), the convention of the benchmarks. A set spanning several zones is mapped to
    earth-centred 3D coordinates, where a straight line is the ground distance at VPR radii.
    """
    zones = [z for z in zones if z]
    has_utm = east is not None and not np.isnan(np.asarray(east, float)).any()
    if has_utm and len(set(zones)) <= 1:
        return np.stack([np.asarray(east, float), np.asarray(north, float)], axis=1)
    if lat is None or np.isnan(np.asarray(lat, float)).any():
        raise DatasetError("positions span several UTM zones but some have no latitude/longitude")
    return latlon_to_ecef(np.asarray(lat, float), np.asarray(lon, float))


def radius_neighbours(xb: np.ndarray, xq: np.ndarray, radius_m: float) -> list[np.ndarray]:
    """For each query row of xq, the sorted indices of xb rows within radius_m (KD-tree, no O(N^2))."""
    if len(xb) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(xq))]
    tree = cKDTree(xb)
    return [np.array(sorted(ids), np.int64) for ids in tree.query_ball_point(xq, r=radius_m)]


def bounding_box(lat: float, lon: float, radius_m: float):
    """((lat_lo, lat_hi), lon ranges) of a lat/lon box that holds the circle of radius_m around (lat, lon):
    the lon ranges are None when every longitude is in (the box reaches a pole, or spans the globe), two
    ranges when the box crosses the antimeridian, one otherwise."""
    dlat = math.degrees(radius_m / EARTH_RADIUS_M)
    lats = (lat - dlat, lat + dlat)
    if abs(lat) + dlat >= 89.0:
        return lats, None
    dlon = math.degrees(radius_m / (EARTH_RADIUS_M * math.cos(math.radians(abs(lat) + dlat))))
    if dlon >= 180.0:
        return lats, None
    lo, hi = lon - dlon, lon + dlon
    if lo < -180.0:
        return lats, [(lo + 360.0, 180.0), (-180.0, hi)]
    if hi > 180.0:
        return lats, [(lo, 180.0), (-180.0, hi - 360.0)]
    return lats, [(lo, hi)]
