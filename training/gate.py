"""What a finished run's model is judged by: its validation result (whitened when the whitening was kept),
the export gate against the untrained default (a sign test, query by query), and the weight its stream
gets in `fused`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vpr.errors import VprError

GATE_P = 0.15  # the export gate: a gain over the default that chance alone gives less often than this


def final(state: dict) -> dict:
    """The validation result of the model a run exports: the best epoch, whitened when the whitening
    was kept."""
    w = state.get("whitening") or {}
    if not w.get("kept"):
        return state["best"]
    return {**state["best"], **{k: w[k] for k in ("recall@1", "recall@5", "hits")}, "whitened": True}


def gate(state: dict) -> dict:
    """Whether a run's best epoch is better than the untrained default on validation beyond what chance
    gives ({"passed", "fixed", "broken", "p"}): the queries it answers right that the default got wrong
    (fixed) against the reverse (broken), by a one-sided sign test. The best epoch was chosen on these
    same queries, so a gain of one or two queries is not evidence (the noise the selection lets through);
    a run of an older version without per-query answers is judged by its R@1, then R@5."""
    best, u = final(state), state["untrained"]
    if best["epoch"] == 0 and not best.get("whitened"):  # epoch 0 of the pyramid head is the default itself
        return {"passed": False, "fixed": 0, "broken": 0, "p": 1.0}
    if "hits" not in best or "hits" not in u or len(best["hits"]) != len(u["hits"]):
        passed = (best["recall@1"], best["recall@5"]) > (u["recall@1"], u["recall@5"])
        return {"passed": passed, "fixed": None, "broken": None, "p": None}
    from scipy.stats import binomtest

    b, d = np.asarray(best["hits"], bool), np.asarray(u["hits"], bool)
    fixed, broken = int((b & ~d).sum()), int((~b & d).sum())
    p = binomtest(fixed, fixed + broken, 0.5, alternative="greater").pvalue if fixed + broken else 1.0
    return {
        "passed": bool(fixed > broken and p < GATE_P),
        "fixed": fixed,
        "broken": broken,
        "p": round(float(p), 4),
    }


MAX_FUSION_WEIGHT = 10.0


def fusion_weight(best: dict, untrained: dict) -> float:
    """The weight of a trained model's stream in `fused` (the untrained default's is 1): the odds of its
    validation top answer being right over the untrained default's odds, from 1 to MAX_FUSION_WEIGHT.
    On Nordland 0.760 against 0.402 validation R@1 gives 4.7, where fusion with the untrained BoVW and
    VLAD streams no longer costs the trained descriptor an answer (at weight 1 it cost 3 of 894)."""

    def odds(r: float) -> float:
        r = min(max(r, 1e-3), 1 - 1e-3)
        return r / (1 - r)

    w = odds(best["recall@1"]) / odds(untrained["recall@1"])
    return round(float(min(max(w, 1.0), MAX_FUSION_WEIGHT)), 3)


def describe_gate(g: dict) -> str:
    """The gate's evidence in words, for the log and the refusal."""
    if g["p"] is None or g["fixed"] is None:
        return "by R@1, then R@5"
    return (
        f"it answers {g['fixed']} validation queries right that the default got wrong and {g['broken']} "
        f"the other way (sign test p = {g['p']:.3f}; the gate asks p < {GATE_P:g})"
    )


def refuse_worse(run_dir: Path, state: dict, force: bool) -> None:
    """VprError naming both numbers when a run's best model is no better than the untrained default
    beyond chance (gate)."""
    best, u = final(state), state["untrained"]
    g = gate(state)
    if force or g["passed"]:
        return
    raise VprError(
        f"{run_dir}: the trained model's validation R@1 {best['recall@1']:.3f} (R@5 {best['recall@5']:.3f}, "
        f"epoch {best['epoch']}) is no better than the untrained default's {u['recall@1']:.3f} "
        f"({u['recall@5']:.3f}) beyond chance ({describe_gate(g)}): the default index is as good; "
        "--force exports it anyway"
    )
