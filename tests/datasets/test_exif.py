"""vpr.datasets.exif: folders of photos with EXIF GPS."""

import numpy as np
import pytest

from tests.helpers import jpg, shared
from vpr.datasets import load_dataset


def _dms(x):
    d = int(abs(x))
    m = int((abs(x) - d) * 60)
    return (float(d), float(m), round(((abs(x) - d) * 60 - m) * 60, 4))


def test_exif_folder_reads_gps_and_skips_the_rest(tmp_path, caplog):
    for i in range(3):
        lat, lon = 55.7 + i * 1e-4, -13.19
        jpg(tmp_path / f"g{i}.jpg", {1: "N", 2: _dms(lat), 3: "W", 4: _dms(lon), 17: 90.0})
    jpg(tmp_path / "nogps.jpg")
    (tmp_path / "broken.jpg").write_bytes(b"not an image at all")
    ds = load_dataset(tmp_path)
    assert ds.format == "exif" and len(ds.database) == 3 and ds.skipped == 2
    assert ds.database[0].lat == pytest.approx(55.7, abs=1e-6) and ds.database[0].lon == pytest.approx(
        -13.19, abs=1e-6
    )
    assert ds.database[0].heading == 90.0 and ds.database[0].zone == "28U"
    assert "without EXIF GPS" in caplog.text and "broken.jpg" in caplog.text


def test_a_folder_without_any_gps_is_read_without_positions(tmp_path, vpr_log):
    jpg(tmp_path / "a.jpg")
    jpg(tmp_path / "sub" / "b.jpg")
    (tmp_path / "notes.jpg").write_bytes(b"not a picture")
    ds = load_dataset(tmp_path, format="exif")
    assert [im.name for im in ds.database] == ["a.jpg", "b.jpg"] and ds.skipped == 1
    assert not any(im.has_position for im in ds.database) and ds.queries == []
    err = vpr_log.text
    assert "none of the 2 images has EXIF GPS tags: reading them without positions" in err
    assert "skipped 1 files that are not readable images: notes.jpg" in err and "Error)" not in err


def test_lund_real_photos():
    ds = load_dataset(shared("lund"))
    assert ds.format == "exif" and len(ds.database) == 29 and ds.skipped == 0
    lat = np.array([im.lat for im in ds.database])
    lon = np.array([im.lon for im in ds.database])
    assert 55.6 < lat.min() and lat.max() < 55.8 and 13.1 < lon.min() and lon.max() < 13.3
    east = np.array([im.easting for im in ds.database])
    north = np.array([im.northing for im in ds.database])
    assert np.hypot(east.max() - east.min(), north.max() - north.min()) < 500  # a few hundred metres
    assert {im.zone for im in ds.database} == {"33U"}
