"""vpr.fusion: weighted reciprocal-rank fusion, against hand-computed scores."""

import numpy as np

from vpr.fusion import rrf


def test_weighted_rrf_hand_computed():
    s, ids = rrf([np.array([5, 7]), np.array([7, 9])], k=10, weights=[1.0, 0.25])
    # 5: 1/11; 7: 1/12 + 0.25/11; 9: 0.25/12
    assert ids.tolist() == [7, 5, 9]
    np.testing.assert_allclose(s, [1 / 12 + 0.25 / 11, 1 / 11, 0.25 / 12], rtol=1e-6)
    s, ids = rrf([np.array([3]), np.array([1])], k=60)  # equal scores: the lower id first
    assert ids.tolist() == [1, 3]


def test_rrf_of_nothing_is_empty():
    s, ids = rrf([np.zeros(0, np.int64)], k=60)
    assert len(s) == 0 and ids.dtype == np.int64
