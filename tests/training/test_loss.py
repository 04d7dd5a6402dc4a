"""training.loss: the ranking loss against a hand-computed value."""

import pytest

from training.loss import ranking_loss

torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")


def test_ranking_loss_hand_computed():
    q = torch.tensor([0.0, 0.0])
    pos = torch.tensor([[0.3, 0.0], [0.1, 0.0]])  # best positive: d^2 = 0.01
    neg = torch.tensor([[0.0, 0.2], [0.5, 0.0], [0.0, 0.1]])  # d^2 = 0.04, 0.25, 0.01
    # hinge(0.01 + 0.1 - d^2) summed: 0.07 + 0 + 0.1
    assert float(ranking_loss(q, pos, neg, 0.1)) == pytest.approx(0.17)
