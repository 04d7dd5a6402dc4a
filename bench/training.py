"""`python -m bench.run training`: does `vpr train` make the product better on places it never saw?

For each split, `vpr train` runs on the training part with its defaults and its model is indexed on the
held-out part, beside the untrained default index, a NetVLAD trained the paper's way (`--head netvlad`)
and the naive baseline (ImageNet Lite0 + global average pooling + exact search). Per model: the learned
descriptor alone (`learned`, exact search) and the default pipeline (`fused`, re-ranked), R@1 / R@5.
- nordland_dev: frames 0-893 for training, 894-1787 for evaluation (summer database, winter queries,
  place labels, +-1 frame; the folder pair as `vpr train` reads it);
- a synthetic city with strong viewpoint and appearance change (seed 31, --places) for training and
  another (seed 32, half as many places) for evaluation;
- fordham_places and gardens_point_sample are too small for a place split (11 and 10 places; `vpr
  train` needs ~35): instead the Nordland model is applied to them (a model used outside its domain).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from vpr import config
from vpr.datasets import load_dataset
from vpr.datasets.base import Dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.evaluation import main as evaluate
from vpr.index import build

from .quality import dev_sets, naive_baseline


def nordland_halves(data: Path) -> tuple[Dataset, Dataset]:
    """(first half, second half) of nordland_dev read as the folder pair it is (place labels, +-1)."""
    ds = load_dataset(data / "nordland_dev", "places", place_tolerance=1)
    half = len(ds.database) // 2
    parts = [(slice(None, half), "1st"), (slice(half, None), "2nd")]
    first, second = (
        Dataset(f"nordland_dev ({n} half)", ds.format, ds.root, ds.database[s], ds.queries[s], 1)
        for s, n in parts
    )
    return first, second


def splits(args, work: Path) -> dict:
    """name -> (training set, held-out set, radius_m, NetVLAD options)."""
    out = {}
    data = Path(args.data).resolve()
    wanted = set(args.sets.split(","))
    if "nordland_dev" in wanted and (data / "nordland_dev").is_dir():
        first, second = nordland_halves(data)
        out["nordland_dev"] = (first, second, 25.0, {"input_size": [256, 128]})
    if "city" in wanted:
        cities = [
            synth_main(SynthConfig(places=n, seed=s, viewpoint=2.5, appearance=2.0), work / f"city_{s}_{n}")
            for s, n in ((31, args.places), (32, args.places // 2))
        ]
        out["synthetic city"] = (load_dataset(cities[0]), load_dataset(cities[1]), 25.0, {})
    return out


def pipeline_recall(model: Path | None, held: Dataset, radius: float, work: Path, name: str) -> dict:
    """R@1/R@5 of the learned descriptor alone (exact search) and of the default pipeline (fused,
    re-ranked) on a held-out set indexed with model (None: the untrained default)."""
    idx = work / f"{name}.idx"
    shutil.rmtree(idx, ignore_errors=True)
    build.main(config.resolve("default"), held, idx, model=model)
    report = evaluate(
        idx, held, work / f"{name}.eval", methods=("learned", "fused"), recall_values=(1, 5), radius_m=radius
    )
    got = {(r["method"], r["stage"]): r["recall"] for r in report["results"]}
    return {"learned": got[("learned", "exact")], "pipeline": got[("fused", "rerank")]}


def bench_training(args) -> dict:
    from training.export import main as export
    from training.train import main as train

    root = Path(args.work) / "training"
    root.mkdir(parents=True, exist_ok=True)
    rows, models = {}, {}
    for name, (train_ds, held, radius, netvlad_opts) in splits(args, root).items():
        work = root / name.replace(" ", "_")
        work.mkdir(exist_ok=True)
        extra = json.loads(args.set or "{}")
        row = {"naive": naive_baseline(held, radius)}
        row["untrained"] = pipeline_recall(None, held, radius, work, "untrained")
        for head, opts in (("pyramid", {}), ("netvlad", netvlad_opts)):
            run = work / f"run_{head}"
            shutil.rmtree(run, ignore_errors=True)  # a fresh run, never a resumed one
            t0 = time.perf_counter()
            train(train_ds, run, {**extra, **opts, "head": head})
            minutes = (time.perf_counter() - t0) / 60
            model = export(work / f"{head}.onnx", run_dir=run, force=True)
            models[(name, head)] = model
            state = json.loads((run / "state.json").read_text())
            row[head] = {
                **pipeline_recall(model, held, radius, work, head),
                "minutes": round(minutes, 1),
                "validation": state["best"],
                "validation_untrained": state["untrained"],
                "history": state["history"],
            }
        rows[name] = row
        print(json.dumps({name: row}, indent=2), flush=True)
    if ("nordland_dev", "pyramid") in models:
        for name, (ds, radius) in dev_sets(Path(args.data)).items():
            if name in ("fordham_places", "gardens_point_sample"):
                work = root / f"cross_{name}"
                work.mkdir(exist_ok=True)
                rows[f"{name} (Nordland model)"] = {
                    "naive": naive_baseline(ds, radius),
                    "untrained": pipeline_recall(None, ds, radius, work, "untrained"),
                    "pyramid": pipeline_recall(
                        models[("nordland_dev", "pyramid")], ds, radius, work, "tuned"
                    ),
                }
    (root / "training.json").write_text(json.dumps(rows, indent=2))
    print(table(rows))
    return rows


def table(rows: dict) -> str:
    cols = [
        ("untrained", "untrained default"),
        ("pyramid", "fine-tuned default"),
        ("netvlad", "NetVLAD head"),
    ]
    head = "| held-out set | naive | " + " | ".join(f"{t}: learned / pipeline" for _, t in cols)
    lines = [head + " | training min (fine-tune / NetVLAD) |", "|---|---|" + "---|" * len(cols) + "---|"]

    def cell(r: dict) -> str:
        return f"{100 * r['1']:.1f} / {100 * r['5']:.1f}"

    for name, r in rows.items():
        cells = [cell(r["naive"])]
        for key, _ in cols:
            cells.append(f"{cell(r[key]['learned'])} ; {cell(r[key]['pipeline'])}" if key in r else "-")
        minutes = " / ".join(
            str(r[k]["minutes"]) for k in ("pyramid", "netvlad") if "minutes" in r.get(k, {})
        )
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {minutes or '-'} |")
    return "\n".join(lines)
