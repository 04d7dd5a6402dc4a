"""`python -m bench.run holdout [--swapped]`: re-ranking's decisions chosen by leave-one-set-out (issue 55
item 1), on the cached indexes of `bench.run quality`.

For each decision (the decisive rule's ratio, the tie-break's margin and window) every candidate value is
replayed on every set (`bench.rules.replay`: the same shortlist, each variant's re-ranking), with "no
re-rank" among the candidates. Then for each set, the value is chosen on the *other* sets (the most
answers fixed minus broken there; a tie goes to the default) and scored on the one left out: the held-out
row gives its R@1 with n and a 95% interval, and the answers it fixed and broke against the retrieval
order. The choice maximises the mean R@1 change over the sets it sees (each set weighs the same). A value
whose held-out broken exceeds its fixed on a set with n >= 10 fails the protocol.
"""

from __future__ import annotations

import json
from pathlib import Path

from vpr.options import default_conf
from vpr.retrieval import Retriever

from . import results
from .rules import replay
from .sweep import cached_sets

NO_RERANK = "no re-rank"


def _fusion(k: float, bovw: float, vlad: float) -> dict:
    return {"k": k, "weights": {"bovw": bovw, "vlad": vlad}}


# decision -> (the option's path, candidate values); the default is among them
DECISIONS = {
    "decisive_ratio": (("decisive_ratio",), (1.25, 1.5, 2.0, 3.0)),
    "tiebreak.margin_sigma": (("tiebreak", "margin_sigma"), (0.5, 1.0, 2.0, 3.0, 5.0)),
    "tiebreak.window": (("tiebreak", "window"), (0.025, 0.05, 0.1)),
    "tiebreak.ratio": (("tiebreak", "ratio"), (1.0, 1.2, 1.5, 2.0)),
    "tiebreak.evidence": (("tiebreak", "evidence"), ("displacement", "ransac")),
    # the fusion's decisions change the shortlist itself: each variant fuses its own, then re-ranks it
    "fusion.weights.bovw": (("fusion", "weights", "bovw"), (0.0, 0.05, 0.1, 0.2)),
    "fusion.weights.vlad": (("fusion", "weights", "vlad"), (0.0, 0.05, 0.1, 0.2)),
    "fusion.k": (("fusion", "k"), (5.0, 10.0, 20.0, 60.0)),
    # the fusion's knobs together: the default, what each chose alone, and beyond the grid's edge
    "fusion": (
        ("fusion",),
        tuple(
            _fusion(*v)
            for v in ((10, 0.1, 0.1), (60, 0.2, 0.2), (10, 0.2, 0.2), (10, 0.3, 0.3), (60, 0.3, 0.3))
        ),
    ),
    "significance.enabled": (("significance", "enabled"), (False, True)),
    "significance.false_alarms": (("significance", "false_alarms"), (0.1, 1.0, 3.0, 10.0)),
    "significance.tiebreak": (("significance", "tiebreak"), (False, True)),
}


def shown(value) -> str:
    """A candidate value as its variant's name spells it (1.5, 0.05, displacement; a fusion: its k and
    local streams' weights, k10/bovw0.1/vlad0.1)."""
    if isinstance(value, dict):
        w = value["weights"]
        return f"k{value['k']:g}/bovw{w['bovw']:g}/vlad{w['vlad']:g}"
    return value if isinstance(value, str) else f"{value:g}"


def _nest(path: tuple[str, ...], value) -> dict:
    out = value
    for key in reversed(path):
        out = {key: out}
    return out


def default_of(path: tuple[str, ...]):
    v = default_conf
    for key in path:
        v = v[key]
    return v


def variants_of(decisions: dict) -> dict[str, dict]:
    """Variant name (`decision=value`) -> query options, one knob changed from the defaults each."""
    out = {}
    for name, (path, values) in decisions.items():
        for v in values:
            out[f"{name}={shown(v)}"] = _nest(path, v)
    return out


def set_rows(index, ds, radius: float, limit: int | None, decisions: dict) -> dict:
    """bench.rules.replay of every candidate of every decision on one set."""
    retrievers = {name: Retriever(index, opts) for name, opts in variants_of(decisions).items()}
    plain = Retriever(index)

    def variant(name: str, r: Retriever):
        if name.startswith("fusion."):  # its own shortlist, re-ranked
            return lambda qf, found: r.rerank(qf, r.shortlist(qf, "fused", 50), 50)
        return lambda qf, found: r.rerank(qf, found, 50)

    variants = {name: variant(name, r) for name, r in retrievers.items()}
    return replay(index, ds, radius, limit, plain, variants)


def net(row: dict, name: str) -> float:
    """A variant's R@1 change on a set, (fixed - broken) / n: every set weighs the same, whatever its n
    (summed answers would let Nordland's 894 queries decide for every other set)."""
    n = row["cells"][NO_RERANK]["n"]
    return 0.0 if name == NO_RERANK or not n else (row["fixed"][name] - row["broke"][name]) / n


def choose(rows: list[dict], names: list[str], preference: dict) -> str:
    """The candidate of the highest mean R@1 change over rows (a tie: the default, then abstaining)."""
    return max(names, key=lambda c: (round(sum(net(r, c) for r in rows), 9), preference.get(c, 0)))


def held_out(rows: dict, decision: str, values, default, min_n: int = 10) -> dict:
    """Per set: the value chosen on the other sets (choose; NO_RERANK among the candidates), and its cell
    on the set left out; and under "all sets", the value chosen on every set (the default it argues for)."""
    names = [NO_RERANK, *(f"{decision}={shown(v)}" for v in values)]
    preference = {NO_RERANK: 1, f"{decision}={shown(default)}": 2}  # ties: the default, then abstaining
    out = {}
    for left, row in rows.items():
        others = [r for s, r in rows.items() if s != left]
        chosen = choose(others, names, preference)
        fixed = 0 if chosen == NO_RERANK else row["fixed"][chosen]
        broke = 0 if chosen == NO_RERANK else row["broke"][chosen]
        cell = row["cells"][chosen]
        out[left] = {
            "chosen": chosen.split("=", 1)[-1] if chosen != NO_RERANK else NO_RERANK,
            "no_rerank": row["cells"][NO_RERANK],
            "held_out": cell,
            "fixed": fixed,
            "broke": broke,
            "fails": cell["n"] >= min_n and broke > fixed,
            "default": row["cells"][f"{decision}={shown(default)}"],
            "default_fixed": row["fixed"][f"{decision}={shown(default)}"],
            "default_broke": row["broke"][f"{decision}={shown(default)}"],
        }
    best = choose(list(rows.values()), names, preference)
    out["all sets"] = {"chosen": best.split("=", 1)[-1] if best != NO_RERANK else NO_RERANK}
    return out


def table(decision: str, default, out: dict) -> str:
    lines = [
        f"**{decision}** (default {shown(default)}):",
        "",
        "| set (held out) | n | no re-rank | the default, in-sample | chosen on the others | held out | fixed | broken |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in out.items():
        if name == "all sets":
            continue
        n = r["no_rerank"]["n"]
        flag = " **fails**" if r["fails"] else ""
        lines.append(
            f"| {name} | {n} | {results.fmt_cell(r['no_rerank'])} | {results.fmt_cell(r['default'])} "
            f"(+{r['default_fixed']} -{r['default_broke']}) | {r['chosen']} | {results.fmt_cell(r['held_out'])}{flag} "
            f"| {r['fixed']} | {r['broke']} |"
        )
    lines += ["", f"Chosen on all the sets: {out['all sets']['chosen']}."]
    return "\n".join(lines)


def bench_holdout(args) -> dict:
    decisions = {k: v for k, v in DECISIONS.items() if not args.decisions or k in args.decisions.split(",")}
    rows = {
        ds.name: set_rows(index, ds, radius, args.limit, decisions)
        for _, index, ds, radius in cached_sets(args)
    }
    (Path(args.work) / "quality").mkdir(parents=True, exist_ok=True)
    (Path(args.work) / "quality" / "holdout_rows.json").write_text(json.dumps(rows, indent=2))
    report = {}
    for decision, (path, values) in decisions.items():
        default = default_of(path)
        report[decision] = held_out(rows, decision, values, default)
        print(table(decision, default, report[decision]) + "\n")
    (Path(args.work) / "quality" / "holdout.json").write_text(json.dumps(report, indent=2))
    return report
