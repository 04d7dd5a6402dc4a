"""`python -m bench.run live`: what live additions cost every query, and what one addition costs.

A real index of a rendered city (`--places`, default 100: its queries are the real queries), then, per
size, a version of that many images written in the index's own format (bench.scale_sim: copies of the
real images' descriptors and words, perturbed). On the first size: query p50/p95 of the full default
query (`Index.query`: extraction, shortlist, re-rank) after 0 and each count of `--additions` live
additions made through `Index.add` (copies of real images' features, durable as in the service), then
the same images compacted into one version (`vpr compact`) and queried again. On every size: the cost
of one addition (`Index.add`: features file, log line, fsyncs, the in-memory structures).

Like bench.scale_sim, the simulated versions hold word-only local features (`store_descriptors: false`)
and no XFeat features: re-ranking verifies by visual words, the tie-break is off.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr import config
from vpr.datasets import load_dataset
from vpr.images import read_image
from vpr.index import Index, build
from vpr.index.compact import main as compact
from vpr.index.record import ImageFeatures
from vpr.retrieval import Retriever

from .scale_sim import CONF, simulate
from .speed import _city, _pcts

SEED = 100


def _base(work: Path, places: int) -> tuple[Path, object]:
    city = load_dataset(_city(places, SEED, work))
    idx = work / f"live_base_{places}.idx"
    if not (idx / "CURRENT").is_file():
        build.main(config.resolve("default", CONF), city, idx)
    return idx, city


def _query_ms(index: Index, images: list[np.ndarray], warm: int = 10) -> dict:
    r = Retriever(index)
    for img in images[:warm]:
        r.query(img)
    times = []
    for img in images:
        t0 = time.perf_counter()
        r.query(img)
        times.append((time.perf_counter() - t0) * 1e3)
    return _pcts(times)


def _add(index: Index, feats: list[ImageFeatures], rows: list[dict], n: int, rng) -> list[float]:
    """n additions (copies of random real images' features, positions as their rows'); ms each."""
    times = []
    for _ in tqdm(range(n), desc="add", unit="img"):
        j = int(rng.integers(len(feats)))
        row = {"name": f"added_{rows[j]['name']}", "lat": rows[j]["lat"], "lon": rows[j]["lon"], "path": ""}
        t0 = time.perf_counter()
        index.add(row, feats[j])
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def bench_live(args) -> dict:
    work = Path(args.work)
    base_dir, city = _base(work, args.places)
    images = [read_image(q.path) for q in city.queries[: args.queries]]
    counts = [int(x) for x in args.additions.split(",") if x]
    sizes = [int(x) for x in args.sizes.split(",") if x]
    rng = np.random.default_rng(0)
    out: dict = {"places": args.places, "queries": len(images), "sizes": {}}
    with Index.load(base_dir) as base:
        real = np.arange(base.num_base)
        feats = base.records(real)
        rows = base.rows(real.tolist())
        for k, n in enumerate(sizes):
            idx = work / f"live_{n}.idx"
            shutil.rmtree(idx, ignore_errors=True)
            simulate(base, n, idx, real)
            res: dict = {"images": n}
            if k == 0:  # the query cost of additions, then compacted
                with Index.load(idx, verify=False) as index:
                    latency = {"0": _query_ms(index, images)}
                    done, adds = 0, []
                    for c in counts:
                        adds += _add(index, feats, rows, c - done, rng)
                        done = c
                        latency[str(c)] = _query_ms(index, images)
                        print(json.dumps({n: {"additions": c, "query_ms": latency[str(c)]}}), flush=True)
                t0 = time.perf_counter()
                compact(idx)
                res["compact_s"] = round(time.perf_counter() - t0, 1)
                with Index.load(idx, verify=False) as index:
                    latency[f"compacted ({len(index)} images)"] = _query_ms(index, images)
                res["query_ms"] = latency
                res["add_ms"] = _pcts(adds)
            else:
                with Index.load(idx, verify=False) as index:
                    res["add_ms"] = _pcts(_add(index, feats, rows, args.add_sample, rng))
            out["sizes"][n] = res
            print(json.dumps({n: res}), flush=True)
            shutil.rmtree(idx, ignore_errors=True)
    (work / "live.json").write_text(json.dumps(out, indent=2))
    print(table(out))
    return out


def table(out: dict) -> str:
    lines = ["| index | live additions | query p50 ms | p95 ms |", "|---|---|---|---|"]
    for n, res in out["sizes"].items():
        for label, q in res.get("query_ms", {}).items():
            lines.append(f"| {int(n):,} | {label} | {q['p50']} | {q['p95']} |")
    lines += ["", "| index | one addition p50 ms | p95 ms |", "|---|---|---|"]
    for n, res in out["sizes"].items():
        lines.append(f"| {int(n):,} | {res['add_ms']['p50']} | {res['add_ms']['p95']} |")
    return "\n".join(lines)
