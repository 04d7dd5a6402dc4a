"""vpr.cli.evaluate: `vpr eval` end to end and its errors."""

import csv
import json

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
    assert (
        "unsupported method 'magic' not in {bovw,vlad,learned,lite1,lite2,fused,netvlad}"
        in capsys.readouterr().err
    )


def test_eval_sequence_adds_a_sequence_stage(city_index, city, tmp_path, capsys):
    out = tmp_path / "eval"
    args = ["eval", str(city_index), str(city), "--out", str(out), "--methods", "netvlad", "--no-rerank"]
    assert cli([*args, "--sequence", "5"]) == 0
    report = json.loads((out / "results.json").read_text())
    rows = {r["stage"]: r for r in report["results"]}
    seq = rows["sequence"]
    assert seq["sequence_length"] == 5 and seq["method"] == "learned x5" and seq["latency_ms"]["p50"] > 0
    # the city's queries are one drive along the database's: five frames find every place
    assert seq["recall"]["1"] == 1.0 >= rows["ann"]["recall"]["1"]
    assert "| learned x5 | sequence |" in capsys.readouterr().out
