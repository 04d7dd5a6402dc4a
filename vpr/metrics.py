"""Recall@N and precision-recall, the numbers papers report, computed their way (`vpr eval` uses them).

Conventions (as in NetVLAD, CosPlace and VPR-Bench): a query's positives are the database images
within radius_m metres (UTM; or sharing its place label); recall@N is the fraction of queries with at
least one positive whose top-N list holds a positive; queries without any positive are excluded and
counted. Ranked lists break score ties by the lower database id. The precision-recall curve uses the
top-1 score (after re-ranking: the top-1 inlier count) as the confidence of each query's answer.
"""

from __future__ import annotations

import numpy as np

RECALL_VALUES = (1, 5, 10, 20)


def correct_at(ranked: list[np.ndarray], positives: list[np.ndarray]) -> np.ndarray:
    """[nq, max_len] bool: whether the database id at each rank is a positive of the query."""
    width = max((len(r) for r in ranked), default=0)
    out = np.zeros((len(ranked), width), bool)
    for q, (r, pos) in enumerate(zip(ranked, positives)):
        out[q, : len(r)] = np.isin(r, pos)
    return out


def recall_at_n(ranked: list[np.ndarray], positives: list[np.ndarray], ns=RECALL_VALUES) -> dict[int, float]:
    """recall@N over the queries that have at least one positive (NaN if there are none)."""
    has_pos = np.array([len(p) > 0 for p in positives], bool)
    if not has_pos.any():
        return {n: float("nan") for n in ns}
    hits = correct_at([r for r, h in zip(ranked, has_pos) if h], [p for p, h in zip(positives, has_pos) if h])
    return {n: float(hits[:, :n].any(axis=1).mean()) if hits.size else 0.0 for n in ns}


def precision_recall(confidence: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(precision, recall) of accepting the top-1 answer above each confidence threshold, high to low.

    recall = accepted correct answers / all queries (with positives), the VPR-Bench convention.
    """
    confidence, correct = np.asarray(confidence, float), np.asarray(correct, bool)
    if len(confidence) == 0:
        return np.array([1.0]), np.array([0.0])
    order = np.argsort(-confidence, kind="stable")
    tp = np.cumsum(correct[order])
    accepted = np.arange(1, len(order) + 1)
    # equal confidences form one threshold: keep the last point of each group
    ranked = confidence[order]
    last = np.r_[ranked[1:] != ranked[:-1], True]  # not np.diff: -inf - -inf is NaN (and a warning)
    precision, recall = (tp / accepted)[last], (tp / len(order))[last]
    return np.r_[1.0, precision], np.r_[0.0, recall]


def auc_pr(precision: np.ndarray, recall: np.ndarray) -> float:
    """Area under the PR curve (step integration over recall, as average precision)."""
    return float(np.sum(np.diff(recall) * precision[1:]))


def recall_at_full_precision(precision: np.ndarray, recall: np.ndarray) -> float:
    """The highest recall reached while precision is still 100%."""
    ok = precision >= 1.0 - 1e-12
    return float(recall[ok].max()) if ok.any() else 0.0


def latency_summary(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {"p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    a = np.asarray(ms, float)
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p95": round(float(np.percentile(a, 95)), 2),
        "max": round(float(a.max()), 2),
    }


# the (position, rotation) thresholds outdoor localization benchmarks report (Aachen, RobotCar Seasons)
POSE_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def pose_recall(pos_err, rot_err_deg, thresholds=POSE_THRESHOLDS) -> dict:
    """Median position / rotation error and the fraction of queries under each (position, degrees)
    threshold; a query without a pose (NaN) counts as a miss."""
    p, r = np.asarray(pos_err, float), np.asarray(rot_err_deg, float)
    n = max(len(p), 1)
    out = {
        "queries": len(p),
        "localized": int(np.isfinite(p).sum()),
        "median_position": float(np.median(np.where(np.isfinite(p), p, np.inf))) if len(p) else float("nan"),
        "median_rotation_deg": float(np.median(np.where(np.isfinite(r), r, np.inf)))
        if len(r)
        else float("nan"),
    }
    for t, deg in thresholds:
        ok = np.isfinite(p) & (p < t) & (r < deg)
        out[f"{t:g}/{deg:g}"] = float(ok.sum() / n)
    return out
