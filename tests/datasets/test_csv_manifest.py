"""vpr.datasets.csv_manifest: CSV manifests (lat/lon, UTM, place labels) and their errors."""

import pytest

from vpr.datasets import ground_truth, load_dataset
from vpr.errors import DatasetError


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
