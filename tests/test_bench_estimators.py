"""bench.estimators: its replay of the tie-break decides as the product does, and counts what another
estimator changes."""

import numpy as np

from bench.estimators import DEFAULT, ESTIMATORS, estimators_set, table
from vpr.datasets import load_dataset
from vpr.datasets.base import ground_truth
from vpr.images import read_image
from vpr.index import Index
from vpr.rerank import PairCache
from vpr.retrieval import Retriever

N = 12  # queries
# near-ties at the top of every query, and a decisive rule no verification reaches: the tie-break runs
FORCED = {"decisive_ratio": 100.0, "tiebreak": {"margin_sigma": 50.0}}


def test_the_replay_reproduces_the_product_and_counts_what_other_estimators_change(city_index, city):
    ds = load_dataset(city)
    fits = {
        DEFAULT: ESTIMATORS[DEFAULT],
        "no inliers": lambda p0, p1, sim: 0,  # never moves a candidate
        "fewest matches": lambda p0, p1, sim: 1000 - len(p0),  # moves the worst-matched near-tie up
    }
    with Index.load(city_index) as index:
        row = estimators_set(index, ds, 25.0, fits, limit=N, options=FORCED)
        # the product's own answers to the same queries
        r = Retriever(index, FORCED)
        ids = index.ids_of(np.arange(len(index)))
        sub = type(ds)(ds.name, ds.format, ds.root, ds.database, ds.queries[:N], ds.place_tolerance)
        moved = right = 0
        for q, pos in zip(ds.queries[:N], ground_truth(sub, 25.0)):
            qf, _ = r.encode(read_image(q.path))
            found = r.shortlist(qf, "fused", 50)
            top = r.rerank(qf, found, 50, PairCache()).matches[0].pos
            moved += int(top != found.positions[0])
            right += int(ids[top] in set(ids[pos].tolist()))
    assert row["queries"] == N and row["tie_break_queries"] == N and row["pairs"] >= 2 * N
    assert row["replay_differs_from_product"] == 0
    est = row["estimators"]
    assert est[DEFAULT]["decisions_changed"] == 0 and est[DEFAULT]["right_at_1"] == right
    assert est[DEFAULT]["fit_ms_p50"] > 0
    assert est["no inliers"]["decisions_changed"] == moved
    assert est["fewest matches"]["decisions_changed"] >= N // 2
    assert est["fewest matches"]["right_at_1"] < right
    lines = table({"city": row}).splitlines()
    assert lines[2].startswith(f"| city ({N}, {N}, ") and "| MAGSAC++ (default) |" in lines[2]
    worst = est["fewest matches"]
    r1 = 100.0 * worst["right_at_1"] / N
    assert lines[4].startswith("|  | fewest matches |") and lines[4].endswith(
        f"| {worst['decisions_changed']} | {r1:.1f} |"
    )


def test_every_estimator_counts_the_inliers_of_a_clean_epipolar_set():
    """On exact correspondences of a moving camera (all inliers) every estimator keeps them all."""
    rng = np.random.default_rng(0)
    pts3 = rng.uniform([-4, -3, 6], [4, 3, 12], (60, 3))
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])

    def project(x, t):
        p = (x + t) @ k.T
        return (p[:, :2] / p[:, 2:]).astype(np.float32)

    p0, p1 = project(pts3, np.zeros(3)), project(pts3, np.array([0.8, 0.1, 0.3]))
    sim = np.arange(len(p0), 0, -1)
    for name, fit in ESTIMATORS.items():
        assert fit(p0, p1, sim) >= 57, name  # a few at the 2-px threshold's edge at most
