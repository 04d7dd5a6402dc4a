"""vpr.cli.query: `vpr query` output and errors."""

import json

from vpr.cli import main as cli


def test_prior_needs_both_coordinates(city_index, city, capsys):
    q = min((city / "images" / "test" / "queries").glob("*.jpg"))
    assert cli(["query", str(city_index), str(q), "--lat", "55.7"]) == 2
    assert "a position prior needs both --lat and --lon" in capsys.readouterr().err


def test_cli_query_json(city_index, city, capsys, tmp_path):
    q = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[3]
    assert cli(["query", str(city_index), str(q), "--method", "vlad", "--top-k", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["matches"]) == 3 and {"id", "name", "lat", "lon", "score"} <= set(out["matches"][0])
    assert out["matches"][0]["id"] == 3 and out["estimate"]["uncertainty_m"] > 0
    assert cli(["query", str(city_index), str(q), "--top-k", "1", "--json", "--inliers"]) == 0
    best = json.loads(capsys.readouterr().out)["matches"][0]
    assert len(best["inlier_matches"]) == best["inliers"] and len(best["model"]) == 3
    assert cli(["query", str(city_index), str(q), "--no-rerank", "--show", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").stat().st_size > 10_000
    not_image = tmp_path / "x.jpg"
    not_image.write_text("hello")
    assert cli(["query", str(city_index), str(not_image)]) == 2
    assert "not a readable image" in capsys.readouterr().err
    assert cli(["query", str(tmp_path), str(q)]) == 2
    assert "not a vpr index" in capsys.readouterr().err
