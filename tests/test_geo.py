"""vpr.geo: UTM zones, metric radius search, the prior's bounding box."""

import numpy as np
import pytest

from vpr import geo
from vpr.datasets import ground_truth, make_image
from vpr.datasets.base import Dataset, positives_by_radius
from vpr.errors import DatasetError


def test_zone_and_round_trip():
    assert geo.zone_of(55.7047, 13.1910) == "33U"
    assert geo.zone_of(60.0, 5.0) == "32V"  # the Norway exception
    e, n, z = geo.latlon_to_utm(40.4406, -79.9959)  # Pittsburgh
    assert z == "17T" and 580_000 < e < 590_000
    lat, lon = geo.utm_to_latlon(e, n, z)
    assert lat == pytest.approx(40.4406, abs=1e-7) and lon == pytest.approx(-79.9959, abs=1e-7)


def test_bad_zone():
    with pytest.raises(DatasetError, match="invalid UTM zone"):
        geo.parse_zone("99Q")


def test_positives_across_a_zone_boundary():
    # 12 E is the 32/33 boundary: points 10 m apart on either side are in different zones
    lat = 50.0
    dlon = 10.0 / (111_320 * np.cos(np.radians(lat)))
    db = [make_image("a.jpg", lat=lat, lon=12.0 - dlon / 2), make_image("far.jpg", lat=lat, lon=12.01)]
    q = [make_image("q.jpg", lat=lat, lon=12.0 + dlon / 2)]
    assert db[0].zone != q[0].zone
    assert [p.tolist() for p in positives_by_radius(db, q, 25.0)] == [[0]]


def test_radius_ground_truth_matches_brute_force():
    rng = np.random.default_rng(0)
    lat0, lon0 = 55.70, 13.19
    pts = rng.uniform(-0.002, 0.002, (300, 2))
    db = [make_image(f"d{i}.jpg", lat=lat0 + a, lon=lon0 + b) for i, (a, b) in enumerate(pts[:200])]
    q = [make_image(f"q{i}.jpg", lat=lat0 + a, lon=lon0 + b) for i, (a, b) in enumerate(pts[200:])]
    gt = ground_truth(Dataset("t", "csv", None, db, q), 25.0)
    xy_db = np.array([[d.easting, d.northing] for d in db])
    for qi, qq in enumerate(q):
        d = np.hypot(xy_db[:, 0] - qq.easting, xy_db[:, 1] - qq.northing)
        assert gt[qi].tolist() == np.nonzero(d <= 25.0)[0].tolist()


@pytest.mark.parametrize(
    "lat, lon, radius_m, lats, lons",
    [
        (55.0, 13.0, 1000.0, (54.991, 55.009), [(12.984, 13.016)]),  # one box, wider in longitude
        (10.0, 179.99, 5000.0, (9.955, 10.045), [(179.944, 180.0), (-180.0, -179.964)]),  # antimeridian
        (-10.0, -179.99, 5000.0, (-10.045, -9.955), [(179.964, 180.0), (-180.0, -179.944)]),
        (88.9, 40.0, 20_000.0, (88.72, 89.08), None),  # the box reaches the pole: every longitude
        (60.0, 0.0, 20_000_000.0, (-119.864, 239.864), None),  # wider than the globe
    ],
)
def test_the_bounding_box_holds_the_circle(lat, lon, radius_m, lats, lons):
    (lo, hi), got = geo.bounding_box(lat, lon, radius_m)
    assert lo == pytest.approx(lats[0], abs=2e-3) and hi == pytest.approx(lats[1], abs=2e-3)
    if lons is None:
        assert got is None
    else:
        assert len(got) == len(lons)
        for (a, b), (ea, eb) in zip(got, lons):
            assert a == pytest.approx(ea, abs=2e-3) and b == pytest.approx(eb, abs=2e-3)
    # every point of the circle is inside the box (brute force over its boundary)
    bearings = np.radians(np.arange(0, 360, 5))
    d = radius_m / geo.EARTH_RADIUS_M
    phi, lam = np.radians(lat), np.radians(lon)
    plat = np.arcsin(np.sin(phi) * np.cos(d) + np.cos(phi) * np.sin(d) * np.cos(bearings))
    plon = lam + np.arctan2(
        np.sin(bearings) * np.sin(d) * np.cos(phi), np.cos(d) - np.sin(phi) * np.sin(plat)
    )
    plat, plon = np.degrees(plat), (np.degrees(plon) + 180) % 360 - 180
    assert (plat >= lo - 1e-9).all() and (plat <= hi + 1e-9).all()
    if got is not None:
        assert all(any(a - 1e-9 <= x <= b + 1e-9 for a, b in got) for x in plon)


def test_a_geo_registered_model_s_point_is_metres_of_its_utm_origin_and_a_lat_lon():
    """vpr sfm aligns a geotagged walk in metres east/north/up of its first photo's UTM position: a
    camera centre comes back as those metres and the lat/lon they are (Lund, 33N)."""
    from vpr.geo import enu_position, haversine_m, latlon_to_utm

    e0, n0, zone = latlon_to_utm(55.7008, 13.1950)
    frame = {"frame": "enu", "zone": zone, "origin": [e0, n0]}
    p = enu_position(frame, (30.0, 40.0, 1.5))
    assert (p["east_m"], p["north_m"], p["up_m"]) == (30.0, 40.0, 1.5)
    assert abs(float(haversine_m(55.7008, 13.1950, p["lat"], p["lon"])) - 50.0) < 0.2  # a 3-4-5 triangle
    e, n, _ = latlon_to_utm(p["lat"], p["lon"], zone)
    assert abs(e - e0 - 30.0) < 0.05 and abs(n - n0 - 40.0) < 0.05
