"""vpr.grow: arrays grown in amortised O(1), and the live additions' sparse BoVW rows and inverted file."""

import numpy as np

from vpr.grow import Grow, SparseRows


def test_grown_arrays_keep_every_row_and_views_are_contiguous():
    g = Grow((3,), np.float32)
    rows = np.random.default_rng(0).random((1000, 3)).astype(np.float32)
    for r in rows[:500]:
        g.append(r)
    g.extend(rows[500:])
    assert len(g) == 1000 and g.view().flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(g.view(), rows)
    sparse = SparseRows.of(
        [
            (np.array([1, 4]), np.array([0.6, 0.8])),
            (np.zeros(0, int), np.zeros(0)),
            (np.array([4]), np.array([1.0])),
        ],
        6,
    )
    assert len(sparse) == 3 and sparse[1][0].size == 0 and sparse[2][0].tolist() == [4]
    np.testing.assert_allclose(sparse.scores(np.array([4, 5]), np.array([0.5, 0.5])), [0.4, 0.0, 0.5])


def test_sparse_scores_equal_the_dense_product_and_an_addition_costs_the_same_at_any_size():
    rng = np.random.default_rng(3)
    rows = []
    for _ in range(300):
        cols = np.unique(rng.integers(0, 200, 30))
        rows.append((cols, rng.random(len(cols)).astype(np.float32)))
    m = SparseRows.of(rows, 200)
    dense = np.zeros((300, 200), np.float32)
    for j, (c, v) in enumerate(rows):
        dense[j, c] = v
    q = np.unique(rng.integers(0, 200, 40))
    qv = rng.random(len(q)).astype(np.float32)
    qd = np.zeros(200, np.float32)
    qd[q] = qv
    np.testing.assert_allclose(m.scores(q, qv), dense @ qd, rtol=1e-5, atol=1e-6)
    for j in (0, 150, 299):
        np.testing.assert_array_equal(m[j][0], rows[j][0])
    # the buffers double: appends touch only their own rows (amortised O(1)), the capacity is < 2x the rows
    g = Grow((), np.int64)
    for i in range(10_000):
        g.append(i)
    assert len(g._buf) < 2 * 10_000 + 16 and g.view()[-1] == 9_999
