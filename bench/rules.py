"""`python -m bench.run rules`: what each re-ranking rule does on its own, on the cached indexes of
`bench.run quality`: `fused` without re-ranking, with RootSIFT's decisive rule only (the tie-break off),
with the XFeat tie-break only (nothing decisive: verification's min_inliers out of reach), and both (the
default). R@1 with n and its 95% interval, and how many answers each rule fixed and broke against the
retrieval order."""

from __future__ import annotations

import json
from pathlib import Path

from tqdm import tqdm

from vpr.images import read_image
from vpr.retrieval import Retriever

from . import results
from .sweep import cached_sets, truth

VARIANTS = {
    "decisive only": {"tiebreak": {"enabled": False}},
    "tie-break only": {"verification": {"min_inliers": 100_000}},
    "both (default)": {},
}


def rules_set(index, ds, radius_m: float, limit: int | None) -> dict:
    retrievers = {name: Retriever(index, opts) for name, opts in VARIANTS.items()}
    plain = next(iter(retrievers.values()))
    variants = {name: (lambda qf, found, r=r: r.rerank(qf, found, 50)) for name, r in retrievers.items()}
    return replay(index, ds, radius_m, limit, plain, variants)


def replay(index, ds, radius_m: float, limit: int | None, plain: Retriever, variants: dict) -> dict:
    """R@1 of `fused` without re-ranking (plain's shortlist of 50) and re-ranked by each of variants
    (name -> rerank(qf, shortlist) -> Reranked), with the answers each fixed and broke against the
    retrieval order: the row of a set in `table`."""
    queries, positives, ids = truth(index, ds, radius_m, limit)
    n, right = 0, {"no re-rank": 0, **dict.fromkeys(variants, 0)}
    fixed, broke = dict.fromkeys(variants, 0), dict.fromkeys(variants, 0)
    for q, pos in tqdm(list(zip(queries, positives)), desc=ds.name, unit="query"):
        if not len(pos):
            continue
        n += 1
        good = set(ids[pos].tolist())
        qf, _ = plain.encode(read_image(q.path))
        found = plain.shortlist(qf, "fused", 50)
        before = int(found.positions[0]) in good if len(found.positions) else False
        right["no re-rank"] += before
        for name, rerank in variants.items():
            done = rerank(qf, found)
            after = bool(done.matches) and done.matches[0].pos in good
            right[name] += after
            fixed[name] += after and not before
            broke[name] += before and not after
    return {
        "columns": list(right),
        "cells": {k: results.recall_cell(v / max(n, 1), n) for k, v in right.items()},
        "fixed": fixed,
        "broke": broke,
    }


def bench_rules(args) -> dict:
    rows = {ds.name: rules_set(index, ds, radius, args.limit) for _, index, ds, radius in cached_sets(args)}
    print(table(rows))
    (Path(args.work) / "quality" / "rules.json").write_text(json.dumps(rows, indent=2))
    if getattr(args, "results", None):
        print(f"wrote {results.save(args.results, as_results(rows))}")
    return rows


def as_results(rows: dict) -> dict:
    """The table as bench.results keeps it: each rule's cell with the answers it fixed and broke."""
    cols = next(iter(rows.values()))["columns"]
    out = {
        name: {
            c: {
                **row["cells"][c],
                **({"fixed": row["fixed"][c], "broke": row["broke"][c]} if c in row["fixed"] else {}),
            }
            for c in cols
        }
        for name, row in rows.items()
    }
    legend = "`fused`; (+F -B): answers fixed and broken against the retrieval order. "
    return {"columns": cols, "rows": out, "legend": legend}


def table(rows: dict) -> str:
    cols = next(iter(rows.values()))["columns"]
    lines = ["| set | n | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, row in rows.items():
        cells = [results.fmt_cell(row["cells"][c]) for c in cols[:1]]
        cells += [
            f"{results.fmt_cell(row['cells'][c])} (+{row['fixed'][c]} -{row['broke'][c]})" for c in cols[1:]
        ]
        lines.append(f"| {name} | {row['cells'][cols[0]]['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
