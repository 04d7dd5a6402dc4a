"""`python -m bench.run seeds`: how many of the tie-break's decisions RANSAC's sampling alone changes, on
the cached indexes of `bench.run quality` (built once if missing).

Each query is re-ranked once by the product; where the tie-break ran, its near-ties' XFeat matches are
kept and the decision is made again under 5 seeds (the matches in the order each seed draws; seed 0 is
the product's own order), by three rules: RANSAC, one fit decides (`ransac: fits 1, ratio 1`, the rule
of two versions ago); RANSAC, a promotion must hold in 3 fits, in each with more than 1.2 times the
top-1's inliers (`ransac: fits 3, ratio 1.2`, the rule before); the product's, the matches that agree on
one displacement, more than 1.2 times the top-1's (vpr.features.evidence.consistent_mask). A query flips when its
5 decisions are not all the same. Per set and rule: flips, promotions, R@1 at seed 0 with its 95%
interval, and R@1's range over the seeds."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from tqdm import tqdm

from vpr.features.evidence import consistent_mask, seeded_inliers
from vpr.images import read_image
from vpr.index import Index
from vpr.rerank import PairCache
from vpr.retrieval import Retriever
from vpr.tiebreak import confirmed, pick

from . import results
from .estimators import near_tie_pairs
from .sweep import cached_sets, truth

SEEDS = 5
RULES = {  # name: (evidence, fits, ratio)
    "ransac: fits 1, ratio 1": ("ransac", 1, 1.0),
    "ransac: fits 3, ratio 1.2 (before)": ("ransac", 3, 1.2),
    "displacement, ratio 1.2 (default)": ("displacement", 1, 1.2),
}


def decide(
    pairs: dict, ties: np.ndarray, rule: tuple, min_inliers: int, base: int, window_px: float = 0.0
) -> int:
    """The candidate index the tie-break puts first (0: the order stands) under rule (evidence, fits,
    ratio), with the fits of base seed base * fits (+ 1, ...); pairs: candidate index -> (query pts, other
    pts); window_px: the displacement's box."""
    evidence, fits, ratio = rule

    def fit(i: int, seed: int) -> int:
        p0, p1 = pairs[i]
        matches = np.stack([np.arange(len(p0))] * 2, axis=1)
        if evidence == "ransac":
            return seeded_inliers(p0, p1, matches, seed)
        order = np.random.default_rng(seed).permutation(len(p0)) if seed else slice(None)
        return int(consistent_mask(p0, p1, matches[order], window_px).sum())

    seed = base * fits
    inliers = np.zeros(max(ties.tolist()) + 1, np.int64)
    for i in ties.tolist():
        inliers[i] = fit(i, seed)
    moved = pick(inliers, ties, min_inliers, ratio)
    if moved is not None and fits > 1 and not confirmed(fit, moved, fits, min_inliers, ratio, seed):
        moved = None
    return 0 if moved is None else moved


def seeds_set(index: Index, ds, radius_m: float, limit: int | None) -> dict:
    r = Retriever(index)
    conf = r.options.tiebreak
    queries, positives, ids = truth(index, ds, radius_m, limit)
    n = tied = replay_wrong = 0
    flips, promoted = dict.fromkeys(RULES, 0), dict.fromkeys(RULES, 0)
    right = {rule: np.zeros(SEEDS, int) for rule in RULES}
    for q, pos in tqdm(list(zip(queries, positives)), desc=ds.name, unit="query"):
        if not len(pos):
            continue
        n += 1
        good = set(ids[pos].tolist())
        qf, _ = r.encode(read_image(q.path))
        found = r.shortlist(qf, "fused", 50)
        cache = PairCache()
        done = r.rerank(qf, found, 50, cache)
        top = done.matches[0].pos if done.matches else -1
        if not any(m.xfeat_inliers is not None for m in done.matches):  # no tie-break: nothing to flip
            for rule in RULES:
                right[rule] += int(top >= 0 and ids[top] in good)
            continue
        tied += 1
        order = [SimpleNamespace(pos=int(p)) for p in found.positions]
        ties, fitted = near_tie_pairs(index, qf, cache.query_xfeat, order, conf, found.learned_spread)
        pairs = {i: (p0, p1) for i, (p0, p1, _) in zip(ties.tolist(), fitted)}
        window = conf["window"] * index.xfeat.options["long_side"]
        for rule, spec in RULES.items():
            picks = [
                order[decide(pairs, ties, spec, conf["min_inliers"], s, window)].pos for s in range(SEEDS)
            ]
            flips[rule] += int(len(set(picks)) > 1)
            promoted[rule] += int(picks[0] != order[0].pos)
            right[rule] += np.array([int(ids[p] in good) for p in picks])
            if spec[0] == conf["evidence"] and (
                spec[0] != "ransac" or spec[1:] == (conf["fits"], conf["ratio"])
            ):
                replay_wrong += int(picks[0] != top)
    return {
        "queries": n,
        "tie_break_queries": tied,
        "replay_differs_from_product": replay_wrong,
        "rules": {
            rule: {
                "flips": flips[rule],
                "promoted": promoted[rule],
                "r1": results.recall_cell(right[rule][0] / max(n, 1), n),
                "r1_over_seeds": [
                    round(float(right[rule].min()) / max(n, 1), 4),
                    round(float(right[rule].max()) / max(n, 1), 4),
                ],
            }
            for rule in RULES
        },
    }


def bench_seeds(args) -> dict:
    rows = {
        ds.name: seeds_set(index, ds, radius, args.limit)
        for _, index, ds, radius in cached_sets(args)
        if index.xfeat is not None
    }
    print(table(rows))
    (Path(args.work) / "quality" / "seeds.json").write_text(json.dumps(rows, indent=2))
    if getattr(args, "results", None):
        print(f"wrote {results.save(args.results, as_results(rows))}")
    return rows


def as_results(rows: dict) -> dict:
    """The table as bench.results keeps it: a row per set and rule."""
    cols = ["tie-break queries", "flips over 5 seeds", "promoted", "R@1 at seed 0", "R@1 over the seeds"]
    out = {}
    for name, row in rows.items():
        for rule, e in row["rules"].items():
            lo, hi = e["r1_over_seeds"]
            cells = [
                row["tie_break_queries"],
                e["flips"],
                e["promoted"],
                e["r1"],
                f"{100 * lo:.1f}-{100 * hi:.1f}",
            ]
            out[f"{name}: {rule}"] = dict(zip(cols, cells))
    legend = "A query flips when its 5 decisions (the matches in 5 orders) are not all the same. "
    return {"columns": cols, "rows": out, "legend": legend}


def table(rows: dict) -> str:
    lines = [
        "| set (queries, tie-break queries) | rule | flips over 5 seeds | promoted | R@1 % [95%] | R@1 range over seeds |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in rows.items():
        head = f"{name} ({row['queries']}, {row['tie_break_queries']})"
        for rule, e in row["rules"].items():
            lo, hi = e["r1_over_seeds"]
            lines.append(
                f"| {head} | {rule} | {e['flips']} | {e['promoted']} | {results.fmt_cell(e['r1'])} | "
                f"{100 * lo:.1f}-{100 * hi:.1f} |"
            )
            head = ""
        if row["replay_differs_from_product"]:
            lines.append(
                f"\n{name}: the replay differs from the product on {row['replay_differs_from_product']} queries"
            )
    return "\n".join(lines)
