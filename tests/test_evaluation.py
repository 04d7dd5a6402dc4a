"""recall@N and PR metrics against hand-computed examples; `vpr eval` end to end."""

import csv
import json

import numpy as np
import pytest

from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.evaluation import auc_pr, precision_recall, recall_at_full_precision, recall_at_n
from vpr.index import build

from .conftest import shared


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


def _check_outputs(out, num_queries):
    report = json.loads((out / "results.json").read_text())
    assert report["num_queries"] == num_queries
    for name in ("results.md", "recall.png", "pr.png", "per_query.csv"):
        assert (out / name).stat().st_size > 100, name
    rows = list(csv.DictReader((out / "per_query.csv").open()))
    assert len(rows) == num_queries * len(report["results"])
    assert {r["stage"] for r in report["results"]} == {"exact", "ann", "rerank"}
    for r in report["results"]:
        assert set(r["recall"]) == {"1", "5", "10", "20"} and r["latency_ms"]["p50"] > 0
        assert 0 <= r["auc_pr"] <= 1 and 0 <= r["recall_at_100p"] <= 1
    return report


def test_eval_cli_on_synthetic_city(city_index, city, tmp_path, capsys):
    out = tmp_path / "eval"
    assert cli(["eval", str(city_index), str(city), "--out", str(out), "--limit", "20"]) == 0
    assert "| fused | rerank |" in capsys.readouterr().out
    report = _check_outputs(out, 20)
    assert report["num_queries_without_positives"] == 0 and report["memory"]["bytes_per_image"]["bovw"] > 0
    rows = list(csv.DictReader((out / "per_query.csv").open()))
    assert all(float(d) < 25 for d in rows[0]["top_distances_m"].split()[:1])


def test_eval_on_gardens_point_day_night(tmp_path):
    data = shared("gardens_point_sample")
    build.main(config.resolve("default"), load_dataset(data), tmp_path / "idx")
    assert cli(["eval", str(tmp_path / "idx"), str(data), "--out", str(tmp_path / "eval")]) == 0
    report = _check_outputs(tmp_path / "eval", 10)
    assert report["ground_truth"] == "place"
    assert list((tmp_path / "eval" / "failures").glob("*.jpg"))  # night queries do fail


def test_eval_counts_queries_without_positives(city_index, city, tmp_path):
    far = tmp_path / "far.csv"
    q = sorted((city / "images" / "test" / "queries").glob("*.jpg"))
    far.write_text("path,lat,lon\n" + f"{q[0]},10.0,10.0\n{q[1]},55.7047,13.1910\n")
    assert cli(["eval", str(city_index), str(far), "--out", str(tmp_path / "e"), "--methods", "vlad"]) == 0
    report = json.loads((tmp_path / "e" / "results.json").read_text())
    assert report["num_queries"] == 2 and report["num_queries_without_positives"] == 1


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "IDX", "CITY", "--out", "o", "--radius-m", "-5"], "argument --radius-m: -5.0 must be > 0"),
        (["eval", "IDX", "CITY", "--out", "o", "--recall", "0,5"], "argument --recall: 0 must be >= 1"),
        (
            ["eval", "IDX", "CITY", "--out", "o", "--recall", "1,x"],
            "argument --recall: 'x' is not an integer",
        ),
        (["query", "IDX", "q.jpg", "--lat", "95", "--lon", "3"], "argument --lat: 95.0 must be <= 90"),
        (["query", "IDX", "q.jpg", "--radius-m", "nan"], "argument --radius-m: 'nan' is not a finite number"),
        (["serve", "IDX", "--port", "99999"], "argument --port: 99999 must be <= 65535"),
    ],
)
def test_bad_numbers_on_the_command_line(city_index, city, argv, message, capsys):
    argv = [str(city_index) if a == "IDX" else str(city) if a == "CITY" else a for a in argv]
    with pytest.raises(SystemExit) as exit_:
        cli(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_prior_needs_both_coordinates(city_index, city, capsys):
    q = min((city / "images" / "test" / "queries").glob("*.jpg"))
    assert cli(["query", str(city_index), str(q), "--lat", "55.7"]) == 2
    assert "a position prior needs both --lat and --lon" in capsys.readouterr().err


def test_eval_bad_method(city_index, city, tmp_path, capsys):
    assert cli(["eval", str(city_index), str(city), "--out", str(tmp_path), "--methods", "magic"]) == 2
    assert "unsupported methods ['magic']" in capsys.readouterr().err
