"""`python -m bench.run quality`: R@1/R@5 of every method, before and after re-ranking, and of a naive
baseline, on the real sets in ../shared/data that have ground truth, computed in one run.

Sets (their README says where they come from): fordham_places (day/night phone photos, by place),
gardens_point_sample (night database, day queries, by place), nordland_dev second half (summer database,
winter queries, +-1 frame; also as sequences of 10 frames, the learned descriptor's `sequence` stage),
lund alternate frames (EXIF GPS, 25 m).
With --city N, also a synthetic city of N places whose queries are rendered with strong appearance change
(`SynthConfig.appearance` 2.5: night-like gamma, colour casts, blur, noise and occluders; seed 7), one
database and one query image per place, a query right when it answers its own place (25 m; places are 30 m
apart).
Naive baseline: ImageNet EfficientNet-Lite0, global average pooling of its last feature map, exact cosine
search (torch; the `train` extra).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from vpr import config
from vpr.cli.args import json_option
from vpr.datasets import load_dataset
from vpr.datasets.base import Dataset, ground_truth
from vpr.errors import VprError
from vpr.evaluation import main as evaluate
from vpr.index import build
from vpr.metrics import recall_at_n

from . import results

SETS = ("fordham_places", "gardens_point_sample", "nordland_dev", "lund")
# nordland_dev's halves are traverses: their rows also rank each winter frame with the 9 before it
# (the `sequence` stage of `vpr eval --sequence 10`, the learned descriptor's), a column of its own
SEQUENCE = 10
CITY_APPEARANCE, CITY_SEED = 2.5, 7


def city_set(work: Path, places: int) -> dict[str, tuple[Dataset, float]]:
    """{"city": (the --city set, its radius)}, rendered under work once (nothing when places is 0)."""
    if not places:
        return {}
    from vpr.datasets.synth import SynthConfig
    from vpr.datasets.synth import main as render

    root = work / f"city_{places}_appearance_{CITY_APPEARANCE}"
    queries = root / "images" / "test" / "queries"
    if not queries.is_dir() or len(list(queries.glob("*.jpg"))) < places:
        render(SynthConfig(places=places, seed=CITY_SEED, appearance=CITY_APPEARANCE), root)
    ds = load_dataset(root)
    return {"city": (dataclasses.replace(ds, name=f"synthetic city ({places} places, appearance 2.5)"), 25.0)}


def dev_sets(data: Path) -> dict[str, tuple[Dataset, float]]:
    """name -> (dataset, radius_m) for every set present under data."""
    out = {}
    if (data / "fordham_places").is_dir():
        ds = load_dataset(data / "fordham_places" / "manifest.csv")
        out["fordham_places"] = (dataclasses.replace(ds, name="fordham_places"), 25.0)
    if (data / "gardens_point_sample").is_dir():
        out["gardens_point_sample"] = (load_dataset(data / "gardens_point_sample", "places"), 25.0)
    if (data / "nordland_dev").is_dir():
        ds = load_dataset(data / "nordland_dev", "places", place_tolerance=1)
        half = len(ds.database) // 2  # the first half is what `vpr train` may see
        out["nordland_dev"] = (
            Dataset("nordland_dev (2nd half)", ds.format, ds.root, ds.database[half:], ds.queries[half:], 1),
            25.0,
        )
    if (data / "lund").is_dir():
        ds = load_dataset(data / "lund", "exif")
        out["lund"] = (
            Dataset("lund (alternate)", ds.format, ds.root, ds.database[0::2], ds.database[1::2]),
            25.0,
        )
    return out


def swapped_sets(sets: dict) -> dict[str, tuple[Dataset, float]]:
    """The same images in other roles: nordland's first half (what the four sets do not evaluate),
    gardens (day database, night queries) and fordham (queries as the database) swapped."""
    out = {}
    if "nordland_dev" in sets:
        ds = sets["nordland_dev"][0]
        full = load_dataset(ds.root, "places", place_tolerance=1)
        half = len(full.database) // 2
        first = Dataset(
            "nordland_dev (1st half)", ds.format, ds.root, full.database[:half], full.queries[:half], 1
        )
        out["nordland_dev_first"] = (first, 25.0)
    for name in ("gardens_point_sample", "fordham_places"):
        if name in sets:
            ds, radius = sets[name]
            out[f"{name}_swapped"] = (
                Dataset(f"{name} (swapped)", ds.format, ds.root, ds.queries, ds.database),
                radius,
            )
    return out


def naive_baseline(ds: Dataset, radius_m: float, long_side: int = 320) -> dict[str, float]:
    """R@1/R@5 of global average pooling over Lite0's last feature map (1280-d), exact cosine search."""
    import torch

    from training.model import load_backbone
    from vpr.images import read_image
    from vpr.learned import normalise, resize_long_side, to_rgb

    net = load_backbone().eval()

    @torch.no_grad()
    def describe(images) -> np.ndarray:
        out = []
        for im in images:
            x = torch.from_numpy(normalise(resize_long_side(to_rgb(read_image(im.path), True), long_side)))
            f = net.extract_features(x[None])[0]
            out.append(f.mean((1, 2)).numpy())
        v = np.stack(out)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    xb, xq = describe(ds.database), describe(ds.queries)
    ranked = np.argsort(-(xq @ xb.T), axis=1, kind="stable")[:, :5]
    positives = ground_truth(ds, radius_m)
    return {str(n): float(v) for n, v in recall_at_n(ranked, positives, (1, 5)).items()}


def bench_quality(args) -> dict:
    try:  # the options first: a bad --set fails before any set loads
        conf = config.resolve(args.preset, json_option(getattr(args, "set", None), "--set"))
    except VprError as exc:
        raise SystemExit(f"error: {exc}") from None
    data = Path(args.data)
    sets = dev_sets(data)
    if not sets:
        raise SystemExit(f"no dev sets under {data} (expected some of {', '.join(SETS)})")
    if getattr(args, "swapped", False):
        sets.update(swapped_sets(sets))
    sets.update(city_set(Path(args.work), getattr(args, "city", 0) or 0))
    if getattr(args, "sets", None):
        names = args.sets.split(",")
        unknown = sorted(set(names) - set(sets))
        if unknown:
            raise SystemExit(f"unknown set(s) {', '.join(unknown)}; valid: {', '.join(sets)}")
        sets = {n: sets[n] for n in names}
    work = Path(args.work) / "quality"
    rows = {}
    for name, (ds, radius) in sets.items():
        idx = work / f"{name}.idx"
        if not (idx / "CURRENT").is_file() or args.rebuild:
            build.main(conf, ds, idx, force=args.rebuild)
        sequence = SEQUENCE if name.startswith("nordland_dev") else None
        report = evaluate(
            idx, ds, work / f"{name}.eval", radius_m=radius, recall_values=(1, 5), sequence=sequence
        )
        n = report["num_queries"] - report["num_queries_without_positives"]
        row = {
            f"{r['method']}/{r['stage']}": cell(r["recall"], n)
            for r in report["results"]
            if r["stage"] != "exact"
        }
        row["naive"] = cell(naive_baseline(ds, radius), n)
        rows[ds.name] = row
    cols = list(dict.fromkeys(c for row in rows.values() for c in row if c != "naive")) + ["naive"]
    out = {"columns": cols, "rows": rows}
    name = getattr(args, "results", None)
    if name:
        about = {"preset": args.preset, "set": json_option(getattr(args, "set", None), "--set") or {}}
        print(f"wrote {results.save(name, out, about)} (python -m bench.run readme puts it in the README)")
    print(
        results.render(
            {
                **out,
                "bench": name or "quality",
                "commit": results.commit(),
                "date": "-",
                "machine": results.machine(),
            }
        )
    )
    (work / "quality.json").write_text(json.dumps(out, indent=2))
    return out


def cell(recall: dict, n: int) -> dict:
    """R@1 with its n and 95% interval (bench.results), R@5 beside it."""
    return {**results.recall_cell(float(recall["1"]), n), "r5": float(recall["5"])}
