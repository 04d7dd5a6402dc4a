"""vpr.index.idmap: positions and ids of a version's images and of live additions and removals."""

import numpy as np

from vpr.index import store
from vpr.index.idmap import IdMap


def _table(city_index):
    return store.ImageTable(store.current_version(city_index) / "images.sqlite")


def test_additions_and_removals_map_ids_to_positions_both_ways(city_index):
    table = _table(city_index)
    removed: set[int] = set()
    ids = IdMap(table, removed)
    n = len(table)
    assert ids.top_id() == n - 1 and len(ids) == n and ids.has_positions
    ids.apply({"op": "add", "id": 100, "row": {"lat": 1.0, "lon": 2.0}})
    ids.apply({"op": "add", "id": 103, "row": {"lat": None, "lon": None}})
    assert ids.pos_of(100) == n and ids.pos_of(103) == n + 1 and ids.pos_of(101) is None
    assert ids.pos_of_ids(np.array([3, 103, 101])).tolist() == [3, n + 1, -1]
    assert ids.ids_of([n + 1, 0, n]).tolist() == [103, int(table.ids[0]), 100]
    assert ids.is_added(100) and not ids.is_added(3) and ids.top_id() == 103
    assert ids.latlon[n].tolist() == [1.0, 2.0] and np.isnan(ids.latlon[n + 1]).all()
    removed.add(3)  # the live segment records the removal, then the map applies it
    ids.apply({"op": "remove", "id": 3})
    assert not ids.alive[3] and ids.alive.sum() == n + 1
    points = ids.map_points(1000)  # live images with a position: 3 removed, 103 without one
    assert [p[0] for p in points] == [int(i) for i in table.ids if i != 3] + [100]
    assert len(ids.map_points(5)) == 5
    table.close()


def test_an_addition_removed_before_it_was_replayed_is_born_dead(city_index):
    """Replaying a log whose removal of an addition is already in the live segment's set (the segment
    applies before the map): the addition's position exists but is not alive."""
    table = _table(city_index)
    ids = IdMap(table, {200})
    ids.apply({"op": "add", "id": 200, "row": {"lat": 1.0, "lon": 2.0}})
    assert ids.pos_of(200) == len(table) and not ids.alive[-1]
    table.close()
