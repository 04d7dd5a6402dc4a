"""`python -m bench.run sweep`: the README's tuning tables, reproduced on the cached indexes of `bench.run
quality` (built once if missing) without rebuilding or re-extracting anything: the query options
(vpr.options) change per call.

Each query is described once; every setting re-ranks the same query through `Retriever.rerank` with its
options, sharing one PairCache per query (RootSIFT verifications and XFeat inliers are computed once).
Tables: R@1 (queries right of all) of `fused`, re-ranked, per tie-break margin (sigma) and per fusion
weight of the local streams (BoVW = VLAD), on the four dev sets (and the swapped ones with --swapped).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr import config
from vpr.datasets.base import ground_truth
from vpr.images import read_image
from vpr.index import Index, build
from vpr.retrieval import PairCache, Retriever

from .quality import city_set, dev_sets, swapped_sets

MARGINS = (0.25, 0.5, 0.75, 1.0, 1.5)
WEIGHTS = (0.0, 0.05, 0.1, 0.2, 0.5)


def settings(margins, weights) -> dict[str, dict]:
    """name -> query options: the tie-break off, each margin, each local-stream weight."""
    out = {"no tie-break": {"tiebreak": {"enabled": False}}}
    out |= {f"margin {m:g}": {"tiebreak": {"margin_sigma": m}} for m in margins}
    out |= {f"weight {w:g}": {"fusion": {"weights": {"bovw": w, "vlad": w}}} for w in weights}
    return out


def sweep_set(index: Index, ds, radius_m: float, options: dict[str, dict], limit: int | None) -> dict:
    """name -> queries right at rank 1 (of the queries with a positive), for each setting."""
    r = Retriever(index)
    resolved = {name: r.options.with_overrides(o) for name, o in options.items()}
    queries, positives, ids = truth(index, ds, radius_m, limit)
    right = dict.fromkeys(options, 0)
    counted = 0
    for q, pos in tqdm(list(zip(queries, positives)), desc=ds.name, unit="query"):
        if not len(pos):
            continue
        counted += 1
        qf, _ = r.encode(read_image(q.path))
        cache = PairCache()
        lists = {}
        for name, opts in resolved.items():
            key = json.dumps(opts.fusion, sort_keys=True)
            if key not in lists:  # the shortlist depends on the fusion only
                lists[key] = r.shortlist(qf, "fused", 50, options=opts)
            done = r.rerank(qf, lists[key], 50, cache, "fused", opts)
            top = done.matches[0].pos if done.matches else -1
            right[name] += int(top >= 0 and ids[top] in set(ids[pos].tolist()))
    return {"queries": counted, **right}


def truth(index: Index, ds, radius_m: float, limit: int | None) -> tuple[list, list, np.ndarray]:
    """(the first `limit` queries of ds, the database positions within radius_m of each, every database
    image's id)."""
    queries = ds.queries[:limit]
    gt_set = type(ds)(ds.name, ds.format, ds.root, ds.database, queries, ds.place_tolerance)
    return queries, ground_truth(gt_set, radius_m), index.ids_of(np.arange(len(index)))


def cached_sets(args) -> Iterator[tuple[str, Index, object, float]]:
    """(name, loaded index, dataset, radius) of each set of `bench.run quality` (--swapped: and the swapped
    ones), on the indexes it caches under --work (built with the default configuration when missing)."""
    data = Path(args.data)
    sets = dev_sets(data)
    if not sets:
        raise SystemExit(f"no dev sets under {data}")
    if args.swapped:
        sets.update(swapped_sets(sets))
    sets.update(city_set(Path(args.work), getattr(args, "city", 0) or 0))
    for name, (ds, radius) in sets.items():
        idx = Path(args.work) / "quality" / f"{name}.idx"
        if not (idx / "CURRENT").is_file():
            build.main(config.resolve("default"), ds, idx)
        with Index.load(idx) as index:
            if index.calibration is None:  # an index built before calibration: measured now, as a build does
                from vpr.calibrate import of_index

                index.calibration = of_index(index)
            yield name, index, ds, radius


def bench_sweep(args) -> dict:
    margins = tuple(float(m) for m in args.margins.split(","))
    weights = tuple(float(w) for w in args.weights.split(","))
    options = settings(margins, weights)
    rows = {
        name: sweep_set(index, ds, radius, options, args.limit)
        for name, index, ds, radius in cached_sets(args)
    }
    print(table(rows, options))
    (Path(args.work) / "quality" / "sweep.json").write_text(json.dumps(rows, indent=2))
    return rows


def table(rows: dict, options: dict) -> str:
    cols = list(options)
    lines = ["| set | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, row in rows.items():
        lines.append(f"| {name} ({row['queries']} queries) | " + " | ".join(str(row[c]) for c in cols) + " |")
    return "\n".join(lines)
