"""bench.holdout: the leave-one-set-out choice never sees the set it is scored on."""

from bench.holdout import NO_RERANK, held_out, variants_of


def _row(n: int, right: dict, fixed: dict, broke: dict) -> dict:
    cells = {k: {"recall": v / n, "hits": v, "n": n, "ci95": [0.0, 1.0]} for k, v in right.items()}
    return {"columns": list(right), "cells": cells, "fixed": fixed, "broke": broke}


def _rows(a_fixed: int, a_broke: int) -> dict:
    """Three sets, decision d with values 1 (the default) and 2; set A's counts for value 2 given."""
    names = [NO_RERANK, "d=1", "d=2"]
    return {
        "A": _row(
            20,
            dict(zip(names, (10, 11, 10 + a_fixed - a_broke))),
            {"d=1": 1, "d=2": a_fixed},
            {"d=1": 0, "d=2": a_broke},
        ),
        "B": _row(50, dict(zip(names, (20, 21, 25))), {"d=1": 2, "d=2": 6}, {"d=1": 1, "d=2": 1}),
        "C": _row(50, dict(zip(names, (30, 30, 29))), {"d=1": 0, "d=2": 1}, {"d=1": 0, "d=2": 2}),
    }


def test_each_set_is_scored_on_the_value_the_other_sets_chose():
    out = held_out(_rows(0, 5), "d", (1, 2), 1)
    # A: chosen on B (+5 of 50 for 2, +1 of 50 for 1) and C (-1 of 50, 0): 2 over 1; A breaks 5, fixes 0
    assert (
        out["A"]["chosen"] == "2" and (out["A"]["fixed"], out["A"]["broke"]) == (0, 5) and out["A"]["fails"]
    )
    # B: chosen on A (-5 of 20 for 2, +1 of 20 for 1) and C: 1
    assert out["B"]["chosen"] == "1" and not out["B"]["fails"]
    # C: on A and B: 1 (+0.07) over 2 (-0.15)
    assert out["C"]["chosen"] == "1" and out["C"]["held_out"]["hits"] == 30


def test_a_sets_own_answers_never_move_its_choice():
    for a_fixed, a_broke in ((0, 9), (9, 0), (3, 3)):
        assert held_out(_rows(a_fixed, a_broke), "d", (1, 2), 1)["A"]["chosen"] == "2"


def test_when_every_value_loses_on_the_others_the_choice_is_to_abstain():
    rows = _rows(0, 5)
    for r in rows.values():
        r["fixed"], r["broke"] = {"d=1": 0, "d=2": 0}, {"d=1": 3, "d=2": 4}
    out = held_out(rows, "d", (1, 2), 1)
    assert out.pop("all sets")["chosen"] == NO_RERANK
    assert all(r["chosen"] == NO_RERANK and r["fixed"] == r["broke"] == 0 for r in out.values())


def test_the_variants_change_one_option_each():
    assert variants_of({"tiebreak.window": (("tiebreak", "window"), (0.025, 0.1))}) == {
        "tiebreak.window=0.025": {"tiebreak": {"window": 0.025}},
        "tiebreak.window=0.1": {"tiebreak": {"window": 0.1}},
    }


def test_every_set_weighs_the_same_whatever_its_size():
    """Six more answers of 894 do not outweigh one of 17 lost: the choice is by mean R@1 change."""
    names = [NO_RERANK, "d=1", "d=3"]
    rows = {
        "big": _row(894, dict(zip(names, (180, 270, 276))), {"d=1": 90, "d=3": 96}, {"d=1": 0, "d=3": 0}),
        "small": _row(17, dict(zip(names, (16, 17, 16))), {"d=1": 1, "d=3": 1}, {"d=1": 0, "d=3": 1}),
        "other": _row(10, dict(zip(names, (5, 7, 7))), {"d=1": 2, "d=3": 2}, {"d=1": 0, "d=3": 0}),
    }
    out = held_out(rows, "d", (1, 3), 1)
    assert out["all sets"]["chosen"] == "1" and out["other"]["chosen"] == "1"
    assert out["small"]["chosen"] == "3"  # seen only on the others, 3 looks better: its held-out cell says
    assert (out["small"]["fixed"], out["small"]["broke"]) == (1, 1)
