"""`python -m bench.run sequence`: R@1 / R@5 of sequence matching against the sequence length L on
nordland_dev's second half (summer database, winter queries, +-1 frame), single images beside it, with
the latency per frame; writes a plot of R@1 against L. Then the sequence step's own cost per frame and
its memory at database sizes of 10,000 and 100,000 (synthetic descriptors of the learned one's size)."""

from __future__ import annotations

import json
import time
import tracemalloc
from pathlib import Path

import numpy as np

from vpr import config
from vpr.evaluation import main as evaluate
from vpr.index import build
from vpr.sequence import SequenceMatcher

from .quality import dev_sets


def bench_sequence(args) -> dict:
    out = _recall(args) if args.recall else {}
    if args.sizes:
        out["cost"] = {n: _cost(int(n)) for n in args.sizes.split(",")}
        print(
            "| database frames | p50 ms / frame | p95 ms / frame | descriptors MB | rows held MB | peak MB |"
        )
        print("|---|---|---|---|---|---|")
        for n, c in out["cost"].items():
            print(
                f"| {int(n):,} | {c['p50_ms']:.1f} | {c['p95_ms']:.1f} | {c['descriptors_mb']:.0f} | "
                f"{c['rows_mb']:.1f} | {c['peak_extra_mb']:.1f} |"
            )
    return out


def _cost(n: int, dim: int = 1920, length: int = 10, frames: int = 60) -> dict:
    """The sequence step alone (similarities, normalisation, velocity lines; no CNN) per query frame on
    a database of n unit descriptors in 10 traverses; the rows it holds and its peak extra memory."""
    rng = np.random.default_rng(0)
    db = rng.standard_normal((n, dim), dtype=np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    m = SequenceMatcher(db, np.arange(n), np.arange(n) * 10 // n, {"length": length})
    stream = m.stream()
    queries = db[rng.integers(0, n, frames)]
    times = []
    tracemalloc.start()
    for q in queries:
        t0 = time.perf_counter()
        stream.top(q, 10)
        times.append((time.perf_counter() - t0) * 1e3)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "p50_ms": float(np.percentile(times[length:], 50)),
        "p95_ms": float(np.percentile(times[length:], 95)),
        "descriptors_mb": db.nbytes / 2**20,
        "rows_mb": sum(r.nbytes for r in stream.rows) / 2**20,
        "peak_extra_mb": peak / 2**20,
    }


def _recall(args) -> dict:
    sets = dev_sets(Path(args.data))
    if "nordland_dev" not in sets:
        raise SystemExit(f"no nordland_dev under {args.data}")
    ds, radius = sets["nordland_dev"]
    work = Path(args.work) / "quality"
    idx = work / "nordland_dev.idx"
    if not (idx / "CURRENT").is_file():
        build.main(config.resolve("default"), ds, idx)
    rows, single = {}, None
    for length in [int(n) for n in args.lengths.split(",")]:
        report = evaluate(
            idx,
            ds,
            work / f"sequence_{length}",
            methods=("learned",),
            recall_values=(1, 5),
            rerank=False,
            radius_m=radius,
            sequence=length,
        )
        by_stage = {r["stage"]: r for r in report["results"]}
        single = by_stage["ann"]["recall"]
        rows[length] = {**by_stage["sequence"]["recall"], "p50_ms": by_stage["sequence"]["latency_ms"]["p50"]}
    print("| L | R@1 | R@5 | p50 ms / frame (incl. encoding) |\n|---|---|---|---|")
    print(f"| single image | {100 * single['1']:.1f} | {100 * single['5']:.1f} | |")
    for length, r in rows.items():
        print(f"| {length} | {100 * r['1']:.1f} | {100 * r['5']:.1f} | {r['p50_ms']:.0f} |")
    _plot(rows, single, work / "sequence_recall.png")
    (work / "sequence.json").write_text(json.dumps({"single": single, "sequence": rows}, indent=2))
    return {"single": single, "sequence": rows}


def _plot(rows: dict, single: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    lengths = list(rows)
    ax.plot(lengths, [100 * rows[n]["1"] for n in lengths], marker="o", label="sequence R@1")
    ax.axhline(100 * single["1"], color="grey", linestyle="--", label="single image R@1")
    ax.set(
        xlabel="sequence length L (frames)",
        ylabel="R@1 (%)",
        title="nordland_dev, summer -> winter",
        ylim=(0, 100),
    )
    ax.set_xticks(lengths)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")
