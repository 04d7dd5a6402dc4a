"""vpr.rerank: the decisive-winner rule and the position estimate."""

import numpy as np
import pytest

from vpr import config, geo
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.evaluation import main as evaluate
from vpr.index import build
from vpr.rerank import Match, decisive_winner, estimate_position


@pytest.mark.parametrize(
    "inliers, expected",
    [
        ([0, 40, 10], 1),  # decisive: >= 12 and >= 1.5x every other
        ([30, 40, 10], None),  # 40 < 1.5 x 30: contested, the retrieval order stands
        ([20, 11, 3], 0),  # the top-1 itself is decisive: nothing moves
        ([5, 11, 3], None),  # nothing reaches 12 inliers
        ([0, 18, 18], None),  # a tie is not decisive
        ([], None),
    ],
)
def test_decisive_winner(inliers, expected):
    assert decisive_winner(inliers, 12, 1.5) == expected


def test_neighbouring_views_support_the_winner_rather_than_contest_it():
    # 40 inliers beat 30 only if the 30 comes from elsewhere: a view 10 m away is the same place
    latlon = np.array([[55.0, 13.0], [55.0, 13.0001], [np.nan, np.nan]])  # 0 and 1 are ~6 m apart
    assert decisive_winner([30, 40, 5], 12, 1.5, latlon) == 1
    far = np.array([[55.0, 13.0], [55.01, 13.0], [np.nan, np.nan]])  # ~1.1 km apart: a rival
    assert decisive_winner([30, 40, 5], 12, 1.5, far) is None
    assert decisive_winner([30, 40, 5], 12, 1.5) is None  # no positions: every other is a rival


def test_abstention_names_missing_positions_rather_than_weak_geometry():

    matches = [Match(1, "a.jpg", None, None, 0.9, inliers=40), Match(2, "b.jpg", None, None, 0.8, inliers=5)]
    est, reason = estimate_position(matches, 12)
    assert est is None and reason == "1 candidates verified, but none has a position (lat/lon) in the index"
    est, reason = estimate_position([Match(2, "b.jpg", 55.0, 13.0, 0.8, inliers=5)], 12)
    assert est is None and reason == "no candidate verified with >= 12 inliers"


def test_rerank_raises_recall_under_strong_viewpoint_change(tmp_path):
    city = synth_main(SynthConfig(places=40, seed=21, viewpoint=2.5, appearance=1.5), tmp_path / "city")
    # VLAD is what is measured: the index skips the learned descriptor
    build.main(
        config.resolve("default", {"global": {"enabled": False}}), load_dataset(city), tmp_path / "idx"
    )
    report = evaluate(
        tmp_path / "idx", load_dataset(city), tmp_path / "eval", methods=("vlad",), recall_values=(1, 5)
    )
    r1 = {r["stage"]: r["recall"]["1"] for r in report["results"]}
    assert r1["rerank"] > r1["ann"] and r1["rerank"] >= 0.95, r1


def test_estimate_weights_the_agreeing_matches_by_their_inliers():
    # two views of one place ~25 m apart (30 and 20 inliers), a rival 1.1 km away (12 inliers: it lowers
    # the confidence) and a view below the 12-inlier threshold (ignored)
    matches = [
        Match(0, "a", 55.0, 13.0, 0.9, inliers=30),
        Match(1, "b", 55.0, 13.0004, 0.8, inliers=20),
        Match(2, "c", 55.01, 13.0, 0.7, inliers=12),
        Match(3, "d", 56.0, 13.0, 0.6, inliers=5),
    ]
    est, reason = estimate_position(matches, 12)
    assert reason is None and est.support == 2
    assert est.lat == pytest.approx(55.0) and est.lon == pytest.approx((30 * 13.0 + 20 * 13.0004) / 50)
    assert est.confidence == pytest.approx(30 / (30 + 12 + 12))  # best / (best + rival + threshold)
    # uncertainty: the inlier-weighted RMS distance of the agreeing views to the estimate, plus 5 m
    gap = float(geo.haversine_m(55.0, 13.0, 55.0, 13.0004))
    rms = ((30 * (0.4 * gap) ** 2 + 20 * (0.6 * gap) ** 2) / 50) ** 0.5
    assert est.uncertainty_m == pytest.approx(rms + 5.0, rel=1e-3) and rms > 5.0


def test_the_estimate_starts_from_the_answer_s_top_match():
    # the answer keeps retrieval order (no decisive winner): the top match, 20 inliers, is place A; place
    # B, 1.1 km away, has more inliers. The estimate is at A (where the answer says), B lowers confidence
    a, b = (55.0, 13.0), (55.01, 13.0)
    matches = [Match(0, "a", *a, 0.9, inliers=20), Match(1, "b", *b, 0.8, inliers=25)]
    est, reason = estimate_position(matches, 12)
    assert reason is None and (est.lat, est.lon) == pytest.approx(a) and est.support == 1
    assert est.confidence == pytest.approx(20 / (20 + 25 + 12))
    # the top match is not verified, a verified view 6 m from it is: the estimate is there
    near = [Match(0, "a", *a, 0.9, inliers=3), Match(2, "a2", 55.0, 13.0001, 0.85, inliers=30)]
    near.append(Match(1, "b", *b, 0.8, inliers=40))
    est, reason = estimate_position(near, 12)
    assert reason is None and est.lat == pytest.approx(55.0) and est.lon == pytest.approx(13.0001)
    # the top match is not verified and nothing verified is near it: no estimate at another place
    est, reason = estimate_position(
        [Match(0, "a", *a, 0.9, inliers=3), Match(1, "b", *b, 0.8, inliers=40)], 12
    )
    assert est is None
    assert (
        reason
        == "the top match (id 0) is not verified with >= 12 inliers and none of the 1 verified candidates is within 50 m of it"
    )


@pytest.mark.parametrize(
    "points, expected",
    [
        ([(10.0, 179.9999), (10.0, -179.9999)], (10.0, 180.0)),  # across the antimeridian: not lon 0
        ([(89.9999, 0.0), (89.9999, 180.0)], (90.0, None)),  # across the pole: the pole, not lat 89.9999
        ([(-33.0, -179.99995), (-33.0, 179.99985)], (-33.0, 179.99995)),
    ],
)
def test_positions_are_averaged_on_the_sphere(points, expected):
    matches = [Match(i, "v", la, lo, 0.9 - i / 10, inliers=30) for i, (la, lo) in enumerate(points)]
    est, reason = estimate_position(matches, 12)
    assert reason is None and est.support == 2
    assert est.lat == pytest.approx(expected[0], abs=1e-6)
    if expected[1] is not None:
        assert abs((est.lon - expected[1] + 180) % 360 - 180) < 1e-6
    assert est.uncertainty_m < 20  # both views are metres from the estimate, not half the globe
