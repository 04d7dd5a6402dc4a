"""vpr.calibrate: re-ranking's null measured on the index's own images, and the gates it implies."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from vpr import calibrate
from vpr.calibrate import NEGATIVES, NULL_M, Tail, null_pairs
from vpr.index import Index
from vpr.options import resolve
from vpr.rerank import significant


def test_the_tail_and_its_gate_against_the_closed_form():
    """X = 3 + Exp(scale 2): P(X >= k) = exp(-(k - 3) / 2), so tests x P = false alarms at
    k = 3 + 2 ln(tests / false alarms); never below the 90th percentile the tail is fitted above."""
    x = 3 + np.random.default_rng(1).exponential(2.0, 100_000)
    t = Tail.fit(x)
    assert t.above == pytest.approx(0.1, abs=0.002) and t.b == pytest.approx(2.0, rel=0.02)
    assert t.gate(50, 1.0) == pytest.approx(3 + 2 * np.log(50), rel=0.01)
    assert t.gate(50, 0.01) == pytest.approx(3 + 2 * np.log(5000), rel=0.01)
    # a test may pass with more than the tail's 10%: the null's own quantile at 1 - false alarms / tests
    assert t.gate(5, 1.0) == pytest.approx(t.quantiles[-1]) == pytest.approx(3 + 2 * np.log(5), rel=0.01)
    assert t.gate(4, 1.0) == pytest.approx(3 + 2 * np.log(4), rel=0.02)  # between two stored quantiles
    assert t.gate(2, 1.0) == pytest.approx(3 + 2 * np.log(2), rel=0.02)  # the median
    assert t.gate(1, 1.0) == 0.0  # more than half the null may pass: it rules out nothing
    assert Tail.fit(x[:19]) is None and Tail.of(None) is None
    assert Tail.of(json.loads(json.dumps(t.record()))) == t  # as the manifest keeps it


def test_null_images_are_never_the_querys_place_and_come_from_its_lower_half():
    rng = np.random.default_rng(0)
    n = 40
    latlon = np.c_[55.7 + np.arange(n) * 0.0005, np.full(n, 13.19)]  # ~55 m apart along a line
    learned = rng.standard_normal((n, 8)).astype(np.float32)
    learned /= np.linalg.norm(learned, axis=1, keepdims=True)
    pairs = null_pairs(n, latlon, None, learned)
    assert len(pairs) == n * NEGATIVES
    from vpr import geo

    for q, d in pairs:
        assert geo.haversine_m(*latlon[q], *latlon[d]) > NULL_M
        sims = learned @ learned[q]
        far = [i for i in range(n) if geo.haversine_m(*latlon[q], *latlon[i]) > NULL_M]
        assert sims[d] <= np.median(sims[far]) + 1e-6  # the lower half of its eligible ranking
    places = [f"p{i // 4}" for i in range(n)]
    assert all(places[q] != places[d] for q, d in null_pairs(n, None, places, learned))
    assert null_pairs(1, None, None, None) == []
    assert null_pairs(n, latlon, None, learned) == pairs  # the same draw every build


def test_the_gates_raise_the_constants_only_with_a_calibration_and_significance_on():
    opts = resolve({})
    cal = {
        "verification": {"values": 200, "u": 10.0, "b": 5.0, "above": 0.1},
        "xfeat": {"values": 200, "u": 30.0, "b": 10.0, "above": 0.1, "quantiles": [20.0, 22.0, 24.0, 27.0]},
        "xfeat_window": opts.tiebreak["window"],
    }
    index = SimpleNamespace(calibration=cal)
    # by default the decisive rule's gate only: the tie-break's lost answers held out (README)
    assert significant(index, opts, 50)[1] == opts.tiebreak
    opts = opts.with_overrides({"significance": {"tiebreak": True}})
    need, tiebreak = significant(index, opts, 50)
    assert need == int(np.ceil(10 + 5 * np.log(50 * 0.1 / 1.0)))  # 19 > the constant 12
    assert tiebreak["min_inliers"] == 27  # 1 false alarm in 5 near-ties: the null's 80th percentile
    strict = opts.with_overrides({"significance": {"false_alarms": 0.01}})
    need, tiebreak = significant(index, strict, 50)
    assert need == int(np.ceil(10 + 5 * np.log(500))) and tiebreak["min_inliers"] == int(
        np.ceil(30 + 10 * np.log(50))
    )
    alone = opts.with_overrides({"significance": {"tiebreak": False}})  # the decisive rule's gate only
    assert significant(index, alone, 50) == (19, opts.tiebreak)
    off = opts.with_overrides({"significance": {"enabled": False}})
    assert significant(index, off, 50) == (opts.min_inliers, opts.tiebreak)
    assert significant(SimpleNamespace(calibration=None), opts, 50) == (opts.min_inliers, opts.tiebreak)
    # a null of the displacement says nothing of RANSAC's inliers: the tie-break's constant stands
    ransac = opts.with_overrides({"tiebreak": {"evidence": "ransac"}})
    assert significant(index, ransac, 50)[1]["min_inliers"] == ransac.tiebreak["min_inliers"]
    low = {**cal, "verification": {"values": 200, "u": 2.0, "b": 1.0, "above": 0.1}}
    assert significant(SimpleNamespace(calibration=low), opts, 50)[0] == opts.min_inliers  # never below


def test_an_index_records_its_calibration(city_index):
    with Index.load(city_index) as index:
        cal = index.calibration
        assert cal is not None and cal["pairs"] >= 20
        v = Tail.of(cal["verification"])
        assert v.values == cal["pairs"] and 0 <= v.u < 100
        assert Tail.of(cal["xfeat"]) is not None and cal["xfeat_window"] == resolve({}).tiebreak["window"]
        # measured again on the loaded index, the same draw and the same counts
        assert calibrate.of_index(index) == cal


def test_bad_significance_options_are_refused_by_name():
    from vpr.errors import ConfigError

    for bad, key in (
        ({"false_alarms": 0}, "false_alarms"),
        ({"enabled": "yes"}, "enabled"),
        ({"tiebreak": 1}, "tiebreak"),
    ):
        with pytest.raises(ConfigError, match=f"query.significance.{key}"):
            resolve({}, {"significance": bad})


def test_what_vpr_index_says_of_a_calibration():
    cal = {
        "pairs": 256,
        "verification": {"values": 256, "u": 10.0, "b": 5.0, "above": 0.1, "quantiles": [6.0, 7.0, 8.0, 9.0]},
        "xfeat": {"values": 256, "u": 30.0, "b": 10.0, "above": 0.1, "quantiles": [20.0, 22.0, 24.0, 27.0]},
    }
    text = calibrate.describe(cal, 50, 5, 1.0, tiebreak=False)
    assert "calibrated on 256 pairs" in text and "moves up with >= 18 inliers" in text  # 10 + 5 ln 5
    assert "the near-ties' gate, off by default: 27 XFeat matches" in text
    assert "a near-tie with >= 27 XFeat matches" in calibrate.describe(cal, 50, 5, 1.0, tiebreak=True)
    assert "not calibrated" in calibrate.describe(None, 50, 5, 1.0, tiebreak=False)
