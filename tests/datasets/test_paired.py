"""vpr.datasets.paired: place-labelled folder pairs (Gardens Point, Nordland)."""

from tests.helpers import jpg, shared
from vpr.datasets import ground_truth, load_dataset


def test_place_labelled_pairs(tmp_path):
    for sub in ("ref", "query"):
        for i in (0, 1, 2):
            jpg(tmp_path / sub / f"{i}.jpg")
    ds = load_dataset(tmp_path)
    assert ds.format == "places" and len(ds.queries) == 3
    assert [g.tolist() for g in ground_truth(ds)] == [[0], [1], [2]]


def test_gardens_point_and_nordland_real():
    gp = load_dataset(shared("gardens_point_sample"))
    assert gp.format == "places" and len(gp.database) == 10 and len(gp.queries) == 10
    assert all(len(g) == 1 for g in ground_truth(gp))
    nl = load_dataset(shared("nordland_dev"), place_tolerance=1)
    assert len(nl.database) == 1788 and ground_truth(nl)[5].tolist() == [4, 5, 6]
