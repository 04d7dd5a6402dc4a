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


def test_folder_pairs_whose_names_do_not_correspond_get_no_place_labels(tmp_path, vpr_log):
    for name in ("database/db1.jpg", "database/db2.jpg", "queries/q1.jpg"):
        jpg(tmp_path / name)
    ds = load_dataset(tmp_path)
    assert ds.format == "places" and len(ds.database) == 2 and len(ds.queries) == 1
    assert all(im.place is None for im in ds.database + ds.queries)  # q1 is not db1's place
    assert "do not say which images show the same place (e.g. db1.jpg, q1.jpg)" in vpr_log.text


def test_sf_toy_is_a_database_and_queries_without_labels():
    ds = load_dataset(shared("sf_toy"))
    assert (len(ds.database), len(ds.queries)) == (17, 5) and not ds.has_places
