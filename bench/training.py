"""`python -m bench.run training`: does `vpr train` beat its own k-means initialisation?

On splits whose training and evaluation places do not overlap, R@1/R@5 of NetVLAD k-means-initialised
(`vpr export --init-only` on the training database) and trained (`vpr train` + `vpr export`), both
evaluated with `vpr eval --methods netvlad` on the held-out half, beside the naive baseline:
- nordland_dev: frames 0-893 for training, 894-1787 for evaluation (summer database, winter queries;
  frames 10 m apart on a line, so positives within 10 m are +-1 frame, negatives beyond 25 m);
- a synthetic city with strong viewpoint and appearance change (seed 31, --places) for training and
  another (seed 32, half as many places) for evaluation.
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from pathlib import Path

from vpr import config
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.evaluate import main as evaluate
from vpr.index import build

from .quality import naive_baseline


def nordland_halves(data: Path, work: Path) -> tuple[Path, Path]:
    """Two CSV manifests (first and second half) with the frames on a line, 10 m apart."""
    summer = sorted((data / "nordland_dev" / "summer").glob("*.png"))
    winter = sorted((data / "nordland_dev" / "winter").glob("*.png"))
    half = len(summer) // 2
    out = []
    for name, frames in (("train", range(half)), ("eval", range(half, len(summer)))):
        path = work / f"nordland_{name}.csv"
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["path", "utm_east", "utm_north", "utm_zone", "role"])
            w.writerows([str(summer[i]), 500000, 10 * i, "33W", "database"] for i in frames)
            w.writerows([str(winter[i]), 500000, 10 * i, "33W", "query"] for i in frames)
        out.append(path)
    return out[0], out[1]


def splits(args, work: Path) -> dict:
    out = {}
    data = Path(args.data).resolve()
    wanted = set(args.sets.split(","))
    if "nordland_dev" in wanted and (data / "nordland_dev").is_dir():
        train, held = nordland_halves(data, work)
        out["nordland_dev"] = (train, held, 10.0, {"input_size": [256, 128]})
    if "city" in wanted:
        cities = [
            synth_main(SynthConfig(places=n, seed=s, viewpoint=2.5, appearance=2.0), work / f"city_{s}_{n}")
            for s, n in ((31, args.places), (32, args.places // 2))
        ]
        out["synthetic city"] = (cities[0], cities[1], 25.0, {})
    return out


def netvlad_recall(model: Path, held, radius: float, work: Path) -> dict:
    """R@1/R@5 of a NetVLAD model on a held-out dataset (indexed with it, exact search, no re-ranking)."""
    idx = work / f"{model.stem}.idx"
    shutil.rmtree(idx, ignore_errors=True)
    build.main(config.resolve("default"), held, idx, netvlad=model)
    report = evaluate(idx, held, work / f"{model.stem}.eval", ("netvlad",), (1, 5), radius, rerank=False)
    row = next(r for r in report["results"] if r["stage"] == "exact")
    return {k: float(v) for k, v in row["recall"].items()}


def bench_training(args) -> dict:
    from training.export import main as export
    from training.train import main as train

    root = Path(args.work) / "training"
    root.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name, (train_path, held_path, radius, extra) in splits(args, root).items():
        work = root / name.replace(" ", "_")
        work.mkdir(exist_ok=True)
        train_ds, held = load_dataset(train_path), load_dataset(held_path)
        conf = {**json.loads(args.set or "{}"), **extra}
        init = export(work / "init.onnx", dataset=train_ds, pca_dim=conf.get("pca_dim"), options=conf)
        t0 = time.perf_counter()
        run = work / "run"
        shutil.rmtree(run, ignore_errors=True)  # a fresh run, never a resumed one
        train(train_ds, run, conf)
        minutes = (time.perf_counter() - t0) / 60
        trained = export(work / "trained.onnx", run_dir=run)
        rows[name] = {
            "naive": naive_baseline(held, radius),
            "k-means init": netvlad_recall(init, held, radius, work),
            "trained": netvlad_recall(trained, held, radius, work),
            "training_minutes": round(minutes, 1),
            "history": json.loads((run / "state.json").read_text())["history"],
        }
        print(json.dumps({name: rows[name]}, indent=2), flush=True)
    print(table(rows))
    return rows


def table(rows: dict) -> str:
    lines = [
        "| set | naive R@1 / R@5 | k-means init | trained | trained / init (R@5) | minutes |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        cells = [
            f"{100 * r[k]['1']:.1f} / {100 * r[k]['5']:.1f}" for k in ("naive", "k-means init", "trained")
        ]
        ratio = r["trained"]["5"] / max(r["k-means init"]["5"], 1e-9)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {ratio:.2f}x | {r['training_minutes']} |")
    return "\n".join(lines)
