"""vpr.ragged: per-image rows packed with offsets, the layout every per-image array uses."""

import numpy as np

from vpr.ragged import Ragged, pack


def test_pack_and_read_back_every_part_including_empty_ones():
    parts = [np.arange(6, dtype=np.float64).reshape(3, 2), np.zeros((0, 2)), np.ones((1, 2))]
    offsets, rows = pack(parts, np.zeros((0, 2)), np.float32)
    assert offsets.tolist() == [0, 3, 3, 4] and offsets.dtype == np.int64
    assert rows.shape == (4, 2) and rows.dtype == np.float32
    r = Ragged(offsets, rows)
    assert len(r) == 3 and [len(p) for p in r.split()] == [3, 0, 1]
    np.testing.assert_array_equal(r[0], parts[0])


def test_no_parts_gives_the_empty_array_of_the_rows_shape():
    offsets, rows = pack([], np.zeros((0, 64), np.int8))
    assert offsets.tolist() == [0] and rows.shape == (0, 64) and rows.dtype == np.int8
    assert len(Ragged(offsets, rows)) == 0
