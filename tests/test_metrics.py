"""vpr.metrics: recall@N and precision-recall against hand-computed values."""

import numpy as np
import pytest

from vpr.metrics import auc_pr, precision_recall, recall_at_full_precision, recall_at_n


def test_recall_at_n_hand_computed():
    # 4 queries; query 2 has no positive (excluded); ranked lists as the search returned them
    ranked = [np.array([3, 1, 2]), np.array([0, 2, 1]), np.array([1, 0, 2]), np.array([2, 3, 0])]
    positives = [np.array([1]), np.array([1, 2]), np.array([], np.int64), np.array([4])]
    r = recall_at_n(ranked, positives, (1, 2, 3))
    # q0: hit at rank 2; q1: hit at rank 2; q3: never -> over 3 queries with positives
    assert r == {1: 0.0, 2: pytest.approx(2 / 3), 3: pytest.approx(2 / 3)}


def test_recall_with_tied_scores_uses_the_ranked_order():
    # ids 5 and 7 tie: the ranked list (ties by lower id) puts 5 first, so a positive 7 is a hit only at N=2
    r = recall_at_n([np.array([5, 7])], [np.array([7])], (1, 2))
    assert r == {1: 0.0, 2: 1.0}
    assert np.isnan(recall_at_n([np.array([1])], [np.array([], np.int64)], (1,))[1])


def test_precision_recall_hand_computed():
    conf = np.array([0.9, 0.8, 0.8, 0.3])
    correct = np.array([True, True, False, True])
    p, r = precision_recall(conf, correct)
    # thresholds: >=0.9 -> 1/1; >=0.8 (tie group) -> 2/3; >=0.3 -> 3/4; recall over 4 queries
    np.testing.assert_allclose(p, [1, 1, 2 / 3, 3 / 4])
    np.testing.assert_allclose(r, [0, 0.25, 0.5, 0.75])
    assert auc_pr(p, r) == pytest.approx(0.25 * 1 + 0.25 * 2 / 3 + 0.25 * 3 / 4)
    assert recall_at_full_precision(p, r) == 0.25
