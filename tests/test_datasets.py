"""Every reader on fixtures the tests create, on ../shared/data/lund, and bad input."""

import json

import numpy as np
import pytest
import scipy.io
from PIL import ExifTags, Image

from vpr.cli import main as cli
from vpr.datasets import detect_format, ground_truth, load_dataset
from vpr.datasets.utm_names import format_name, parse_name
from vpr.errors import DatasetError

from .conftest import shared


def _jpg(path, exif_gps=None, size=(32, 24)):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = Image.new("RGB", size, (120, 80, 40))
    exif = img.getexif()
    if exif_gps:
        exif.get_ifd(ExifTags.IFD.GPSInfo).update(exif_gps)
    img.save(path, exif=exif)
    return path


def _dms(x):
    d = int(abs(x))
    m = int((abs(x) - d) * 60)
    return (float(d), float(m), round(((abs(x) - d) * 60 - m) * 60, 4))


def test_exif_folder_reads_gps_and_skips_the_rest(tmp_path, caplog):
    for i in range(3):
        lat, lon = 55.7 + i * 1e-4, -13.19
        _jpg(tmp_path / f"g{i}.jpg", {1: "N", 2: _dms(lat), 3: "W", 4: _dms(lon), 17: 90.0})
    _jpg(tmp_path / "nogps.jpg")
    (tmp_path / "broken.jpg").write_bytes(b"not an image at all")
    ds = load_dataset(tmp_path)
    assert ds.format == "exif" and len(ds.database) == 3 and ds.skipped == 2
    assert ds.database[0].lat == pytest.approx(55.7, abs=1e-6) and ds.database[0].lon == pytest.approx(
        -13.19, abs=1e-6
    )
    assert ds.database[0].heading == 90.0 and ds.database[0].zone == "28U"
    assert "without EXIF GPS" in caplog.text and "broken.jpg" in caplog.text


def test_exif_folder_without_any_gps(tmp_path):
    _jpg(tmp_path / "a.jpg")
    with pytest.raises(DatasetError, match="none of the 1 images has EXIF GPS"):
        load_dataset(tmp_path, format="exif")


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


def test_csv_latlon_with_roles(tmp_path):
    (tmp_path / "m.csv").write_text(
        "path,lat,lon,heading,timestamp,role\n"
        "a.jpg,55.7,13.19,10,2020-01-01,database\nb.jpg,55.7001,13.19,,,query\n"
    )
    ds = load_dataset(tmp_path / "m.csv")
    assert ds.format == "csv" and len(ds.database) == 1 and len(ds.queries) == 1
    assert ds.database[0].path == tmp_path / "a.jpg" and ds.database[0].heading == 10.0
    assert [g.tolist() for g in ground_truth(ds, 25)] == [[0]]


def test_csv_utm_variant(tmp_path):
    (tmp_path / "m.csv").write_text("path,utm_east,utm_north,utm_zone\na.jpg,386324.75,6174697.04,33U\n")
    im = load_dataset(tmp_path / "m.csv").database[0]
    assert im.lat == pytest.approx(55.7047, abs=1e-6) and im.lon == pytest.approx(13.191, abs=1e-6)


def test_csv_place_labels_with_tolerance(tmp_path):
    rows = ["path,place,role"] + [f"db/{i}.png,{i},database" for i in range(10)] + ["q/4.png,4,query"]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    assert ground_truth(load_dataset(tmp_path / "m.csv"), 25)[0].tolist() == [4]
    assert ground_truth(load_dataset(tmp_path / "m.csv", place_tolerance=1), 25)[0].tolist() == [3, 4, 5]


@pytest.mark.parametrize(
    "text, message",
    [
        ("path,lat\na.jpg,55\n", "lacks required columns"),
        ("path,lat,lon\na.jpg,55.7,east\n", "line 2: field 'lon' is not a number"),
        ("path,lat,lon\na.jpg,95,13\n", "line 2: lat/lon out of range"),
        ("path,lat,lon,role\na.jpg,55,13,sideways\n", "line 2: field 'role'"),
        ("path,lat,lon\n", "no database rows"),
    ],
)
def test_csv_errors_name_file_and_line(tmp_path, text, message):
    (tmp_path / "m.csv").write_text(text)
    with pytest.raises(DatasetError, match=message) as exc:
        load_dataset(tmp_path / "m.csv")
    assert "m.csv" in str(exc.value)


def test_utm_names_round_trip_and_benchmark_tree(tmp_path):
    name = format_name(386324.75, 6174697.04, 33, "U", 55.7047, 13.191, pano_id="p1", heading=45.0)
    im = parse_name(tmp_path / name)
    assert im.zone == "33U" and im.heading == 45.0 and im.lat == pytest.approx(55.7047)
    root = tmp_path / "bench"
    for sub, north in (("database", 0.0), ("database", 100.0), ("queries", 5.0)):
        _jpg(
            root
            / "images"
            / "test"
            / sub
            / format_name(386324.75, 6174697.04 + north, 33, "U", 0, 0, pano_id=f"{sub}{north}")
        )
    ds = load_dataset(root)
    assert ds.format == "benchmark" and len(ds.database) == 2 and len(ds.queries) == 1
    assert [g.tolist() for g in ground_truth(ds, 25)] == [[0]]
    flat = load_dataset(root / "images" / "test" / "database", format="utm-names")
    assert len(flat.database) == 2 and flat.format == "utm-names"


def test_utm_name_bad_field(tmp_path):
    with pytest.raises(DatasetError, match="field 'utm_north' is not a number"):
        parse_name(tmp_path / "@386324.75@north@33@U@55.7@13.19@@@@@@@@@.jpg")


def _dbstruct(path, utm_db, utm_q):
    s = {
        "whichSet": "test",
        "dbImage": np.array([f"db/{i:03d}.jpg" for i in range(utm_db.shape[1])], dtype=object),
        "utmDb": utm_db,
        "qImage": np.array([f"q/{i:03d}.jpg" for i in range(utm_q.shape[1])], dtype=object),
        "utmQ": utm_q,
        "numDb": utm_db.shape[1],
        "numQ": utm_q.shape[1],
        "posDistThr": 25.0,
        "posDistSqThr": 625.0,
        "nonTrivPosDistSqThr": 100.0,
    }
    scipy.io.savemat(path, {"dbStruct": s})


def test_pittsburgh_mat(tmp_path):
    utm_db = np.array([[585000.0, 585100.0, 585010.0], [4477000.0, 4477000.0, 4477000.0]])
    _dbstruct(tmp_path / "pitts30k_test.mat", utm_db, np.array([[585005.0], [4477000.0]]))
    ds = load_dataset(tmp_path / "pitts30k_test.mat")
    assert ds.format == "mat" and len(ds.database) == 3 and len(ds.queries) == 1
    assert ds.database[0].zone == "17T" and ds.database[0].lat == pytest.approx(40.44, abs=0.01)
    assert ds.database[1].path == tmp_path / "db" / "001.jpg"
    assert ground_truth(ds, 25)[0].tolist() == [0, 2]


def test_corrupt_and_wrong_mat(tmp_path):
    (tmp_path / "bad.mat").write_bytes(b"MATLAB 5.0 MAT-file garbage" + bytes(200))
    with pytest.raises(DatasetError, match="not a readable MATLAB file"):
        load_dataset(tmp_path / "bad.mat")
    scipy.io.savemat(tmp_path / "other.mat", {"x": np.ones(3)})
    with pytest.raises(DatasetError, match="no 'dbStruct' variable"):
        load_dataset(tmp_path / "other.mat")
    _dbstruct(tmp_path / "short.mat", np.ones((2, 3)), np.ones((3, 1)))
    with pytest.raises(DatasetError, match="utmQ"):
        load_dataset(tmp_path / "short.mat")


def test_msls_city(tmp_path):
    for part, keys in (("database", ["k1", "k2"]), ("query", ["k3"])):
        d = tmp_path / "melbourne" / part
        d.mkdir(parents=True)
        post = ["key,easting,northing,night,view_direction"] + [
            f"{k},{320000 + i * 50},{5810000},0,Forward" for i, k in enumerate(keys)
        ]
        raw = ["key,lon,lat,ca,captured_at,pano"] + [f"{k},144.9,-37.8,90,1500000000,False" for k in keys]
        (d / "postprocessed.csv").write_text("\n".join(post) + "\n")
        (d / "raw.csv").write_text("\n".join(raw) + "\n")
    ds = load_dataset(tmp_path / "melbourne")
    assert ds.format == "msls" and len(ds.database) == 2 and len(ds.queries) == 1
    assert ds.database[0].path.name == "k1.jpg" and ds.database[0].heading == 90.0
    assert ground_truth(ds, 25)[0].tolist() == [0]


def test_place_labelled_pairs(tmp_path):
    for sub in ("ref", "query"):
        for i in (0, 1, 2):
            _jpg(tmp_path / sub / f"{i}.jpg")
    ds = load_dataset(tmp_path)
    assert ds.format == "places" and len(ds.queries) == 3
    assert [g.tolist() for g in ground_truth(ds)] == [[0], [1], [2]]


def test_gardens_point_and_nordland_real():
    gp = load_dataset(shared("gardens_point_sample"))
    assert gp.format == "places" and len(gp.database) == 10 and len(gp.queries) == 10
    assert all(len(g) == 1 for g in ground_truth(gp))
    nl = load_dataset(shared("nordland_dev"), place_tolerance=1)
    assert len(nl.database) == 1788 and ground_truth(nl)[5].tolist() == [4, 5, 6]


def test_missing_and_empty_paths(tmp_path):
    with pytest.raises(DatasetError, match="no such file or folder"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="the folder is empty"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt.bak").write_text("x")
    with pytest.raises(DatasetError, match="cannot tell the dataset format"):
        detect_format(tmp_path / "stuff")


def test_dataset_info_cli(tmp_path, capsys, city):
    assert cli(["dataset", "info", str(city), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "benchmark" and info["database_images"] == 40 and info["queries"] == 40
    assert info["queries_with_positive"] == 40 and info["bbox"][0] == pytest.approx(55.7047, abs=0.01)
    assert cli(["dataset", "info", str(tmp_path / "missing")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
