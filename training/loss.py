"""The weakly supervised ranking loss of NetVLAD.

L = sum_j max(0, min_i d^2(q, p_i) + m - d^2(q, n_j)) with squared Euclidean distances, margin m = 0.1,
the best potential positive only, and a sum over every violating negative. torch.nn.TripletMarginLoss
differs: it uses non-squared distances (p-norm), one positive per triplet (no min over potential
positives) and averages over triplets instead of summing over the negatives of one tuple.
"""

from __future__ import annotations

import torch


def ranking_loss(
    q: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor, margin: float = 0.1
) -> torch.Tensor:
    """q [D], positives [P, D], negatives [N, D] -> scalar loss of one training tuple."""
    d_pos = ((positives - q) ** 2).sum(1).min()
    d_neg = ((negatives - q) ** 2).sum(1)
    return torch.clamp(d_pos + margin - d_neg, min=0).sum()
