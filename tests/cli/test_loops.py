"""vpr.cli.loops (and vpr.traverse): `vpr loops` on a route driven twice, and its bad inputs."""

import csv
import json

import cv2
import numpy as np
import pytest

from vpr.cli import main as cli


def test_a_route_driven_twice_closes_its_loops(city, tmp_path, capsys):
    """The synthetic city's two traverses as one (database folder, then queries): every second-pass frame
    revisits its place, no first-pass frame does; loops are judged by position."""
    out = tmp_path / "loops.csv"
    assert (
        cli(["loops", str(city), "--out", str(out), "--window", "5", "--plot", str(tmp_path / "pr.png")]) == 0
    )
    text = capsys.readouterr().out
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 80 and rows[0]["match"] == ""  # 40 places, twice; the first frames have no candidates
    pr = json.loads((tmp_path / "loops_pr.json").read_text())
    assert pr["truth"] == "position" and pr["with_revisit"] >= 40
    here = pr["at_min_inliers"]
    assert here["precision"] == 1.0 and here["recall"] >= 0.8, here
    assert pr["recall_at_100_precision"] >= 0.8
    second = [r for r in rows[40:] if r["loop"] == "True"]
    assert len(second) >= 36 and all(int(r["inliers"]) >= 40 for r in second)
    assert all(r["loop"] == "False" for r in rows[:40])  # the first pass revisits nothing
    assert all(r["match_name"].startswith("database/") for r in second)
    # the gate is the stream's, and the command says what it fitted
    assert "geometry alone closes a loop at >=" in text and "false loop(s) are expected" in text
    assert {r["route"] for r in rows if r["loop"] == "True"} <= {"sequence", "geometry"}
    assert (
        "judged by position" in text
        and (tmp_path / "pr.png").is_file()
        and (tmp_path / "pr_map.png").is_file()
    )
    # a rerun resumes from the cached features and answers the same
    assert cli(["loops", str(city), "--out", str(tmp_path / "again.json"), "--window", "5"]) == 0
    again = json.loads((tmp_path / "again.json").read_text())["loops"]
    assert [(r["match"], r["inliers"]) for r in again] == [
        (int(r["match"]) if r["match"] else "", int(r["inliers"])) for r in rows
    ]


def test_bad_inputs_are_one_line(tmp_path, capsys):
    one = tmp_path / "one"
    one.mkdir()
    cv2.imwrite(str(one / "a.png"), np.full((64, 64, 3), 90, np.uint8))
    assert cli(["loops", str(one), "--out", str(tmp_path / "l.csv")]) == 2
    assert "a traverse needs at least 2 frames, found 1" in capsys.readouterr().err
    assert cli(["loops", str(one), "--out", str(tmp_path / "l.txt")]) == 2
    assert "name a .csv or .json file" in capsys.readouterr().err
    cv2.imwrite(str(one / "b.png"), np.full((64, 64, 3), 30, np.uint8))
    assert cli(["loops", str(one), "--out", str(tmp_path / "l.csv"), "--window-s", "3"]) == 2
    assert "--window-s needs a time for every frame" in capsys.readouterr().err
    assert (
        cli(["loops", str(one), "--out", str(tmp_path / "l.csv"), "--model", str(tmp_path / "no.onnx")]) == 2
    )
    err = capsys.readouterr().err
    assert "no.onnx: no such model" in err.strip().splitlines()[-1] and "Traceback" not in err
    with pytest.raises(SystemExit) as bad:
        cli(["loops", str(one), "--out", str(tmp_path / "l.csv"), "--contrast", "-1"])
    assert bad.value.code == 2 and "must be >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad:
        cli(["loops", str(one), "--out", str(tmp_path / "l.csv"), "--window", "-2"])
    assert bad.value.code == 2
    assert "must be >= 0" in capsys.readouterr().err


def test_a_walk_without_revisits_says_precision_and_recall_are_undefined(city, tmp_path, capsys):
    """One pass of the city (no place seen twice): no numbers for undefined values (was: precision 1.000,
    recall 0.000 over 0 revisits)."""
    walk = city / "images" / "test" / "database"
    assert cli(["loops", str(walk), "--out", str(tmp_path / "l.csv"), "--window", "5"]) == 0
    text = capsys.readouterr().out
    assert "none of the 34 frames judged revisits a place, so precision and recall are undefined" in text
    assert "precision 1.000" not in text and "recall 0.000" not in text
