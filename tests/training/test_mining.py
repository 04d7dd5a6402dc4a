"""training.mining: GPS positives and negatives."""

import numpy as np

from training.mining import GPSMiner, needs_refresh


def test_mining_respects_the_gps_radii():
    xb = np.array([[0.0, 0], [5, 0], [9.9, 0], [15, 0], [26, 0], [40, 0], [100, 0]])
    xq = np.array([[0.0, 0]])
    m = GPSMiner(xb, xq, num_candidates=3, num_hard=2, seed=0)
    assert m.positives[0].tolist() == [0, 1, 2]  # <= 10 m; 15 m is neither positive nor negative
    assert m.negatives(0).tolist() == [4, 5, 6]  # > 25 m only
    cache = np.array([[0.0], [0], [0], [0], [0.1], [0.5], [0.2]])
    hard = m.hard_negatives(0, np.array([0.0]), cache)
    assert hard.tolist() == [4, 6]  # the two negatives nearest in descriptor space
    assert m.previous_hard[0].tolist() == [4, 6]  # remembered for the next mining round
    assert m.best_positive(0, np.array([0.0]), np.array([[1.0], [0.2], [0.9], [0], [0], [0], [0]])) == 1
    assert [needs_refresh(s, 100) for s in (0, 1, 99, 100, 200)] == [True, False, False, True, True]
    assert m.trainable().tolist() == [0]
