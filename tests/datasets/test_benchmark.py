"""vpr.datasets.benchmark: the @UTM@ file naming and the benchmark tree."""

import pytest

from tests.helpers import jpg
from vpr.datasets import ground_truth, load_dataset
from vpr.datasets.benchmark import format_name, parse_name
from vpr.errors import DatasetError


def test_utm_names_round_trip_and_benchmark_tree(tmp_path):
    name = format_name(386324.75, 6174697.04, 33, "U", 55.7047, 13.191, pano_id="p1", heading=45.0)
    im = parse_name(tmp_path / name)
    assert im.zone == "33U" and im.heading == 45.0 and im.lat == pytest.approx(55.7047)
    root = tmp_path / "bench"
    for sub, north in (("database", 0.0), ("database", 100.0), ("queries", 5.0)):
        jpg(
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
