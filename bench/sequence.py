"""`python -m bench.run sequence`: R@1 / R@5 of sequence matching against the sequence length L on
nordland_dev's second half (summer database, winter queries, +-1 frame), single images beside it, with
the latency per frame; writes a plot of R@1 against L."""

from __future__ import annotations

import json
from pathlib import Path

from vpr import config
from vpr.evaluate import main as evaluate
from vpr.index import build

from .quality import dev_sets


def bench_sequence(args) -> dict:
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
            methods=("netvlad",),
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
    return rows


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
