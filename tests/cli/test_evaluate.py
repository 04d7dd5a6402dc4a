"""vpr.cli.evaluate: `vpr eval` end to end and its errors."""

import csv

from tests.helpers import check_outputs
from vpr.cli import main as cli


def test_eval_cli_on_synthetic_city(city_index, city, tmp_path, capsys):
    out = tmp_path / "eval"
    assert cli(["eval", str(city_index), str(city), "--out", str(out), "--limit", "20"]) == 0
    assert "| fused | rerank |" in capsys.readouterr().out
    report = check_outputs(out, 20)
    assert report["num_queries_without_positives"] == 0 and report["memory"]["bytes_per_image"]["bovw"] > 0
    rows = list(csv.DictReader((out / "per_query.csv").open()))
    assert all(float(d) < 25 for d in rows[0]["top_distances_m"].split()[:1])


def test_eval_bad_method(city_index, city, tmp_path, capsys):
    assert cli(["eval", str(city_index), str(city), "--out", str(tmp_path), "--methods", "magic"]) == 2
    assert "unsupported methods ['magic']" in capsys.readouterr().err
