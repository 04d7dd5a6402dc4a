"""`python -m bench.run loops`: loop closures (vpr.loops) on two-pass streams, single frames against
sequences, with either verifier: the synthetic city's route driven twice (its database, then its
queries), `nordland_dev`'s second half, summer then winter (place labels, +-1 frame), described by the
default model and by one `vpr train` fitted on the first half, and Gardens Point's two passes (day, then
night). Per stream, verifier and sequence length: the loops reported at the default threshold, their
precision and recall, and recall at 100% precision (the number a pose graph needs)."""

from __future__ import annotations

from pathlib import Path

from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.loops import at_threshold, detect, loops_conf, precision_recall, revisits, truth_kind
from vpr.traverse import load_traverse

from . import results
from .training import nordland_halves

LENGTHS = (1, 10, 20)


def streams(data: Path, work: Path) -> dict[str, tuple[Path, int, int, Path | None]]:
    """name -> (folder or manifest, window, place tolerance, model or None) of each stream present."""
    city = work / "loops_city_40_11"
    if not (city / "images").is_dir():
        synth_main(SynthConfig(places=40, seed=11), city)
    out = {"synthetic city, route twice (80)": (city, 5, 0, None)}
    if (data / "nordland_dev").is_dir():
        first, second = nordland_halves(data)
        stream = work / "nordland_2nd_half.csv"  # summer's second half, then winter's: one manifest
        lines = [f"{im.path.resolve()},{im.place}" for im in [*second.database, *second.queries]]
        stream.write_text("path,place\n" + "\n".join(lines) + "\n")
        name = "nordland_dev 2nd half, summer then winter (1,788)"
        out[name] = (stream, 50, 1, None)
        out[f"{name}, trained on the 1st half"] = (stream, 50, 1, trained_model(first, work))
    if (data / "gardens_point_sample").is_dir():
        out["gardens_point_sample day, then night (20)"] = (data / "gardens_point_sample", 5, 0, None)
    return out


def trained_model(train_set, work: Path) -> Path:
    """`vpr train` with its defaults on train_set, exported (once: reused from work on a rerun)."""
    from training.export import main as export
    from training.train import main as train

    model = work / "nordland_1st_half.onnx"
    if not model.is_file():
        run = work / "run_nordland_1st_half"
        train(train_set, run, {})
        export(model, run_dir=run)
    return model


def bench_loops(args) -> dict:
    work = Path(args.work) / "loops"
    rows = {}
    for name, (folder, window, tolerance, model) in streams(Path(args.data), work).items():
        cache = work / f"{folder.stem}{'_' + model.stem if model else ''}.work"
        trav = load_traverse(folder, cache, 1, True, model=model)
        limits = trav.window_limits(window, None)
        truth = revisits(trav.images, truth_kind(trav.images), 25.0, tolerance)
        for verifier in ("rootsift", "xfeat-ransac", "xfeat"):
            for length in LENGTHS:
                conf = loops_conf({"window": window, "verifier": verifier, "sequence": length})
                cands = detect(trav.learned, trav.features, conf, limits=limits, progress=False)
                pr = precision_recall(cands, truth, limits, length)
                key = "min_inliers" if length == 1 else "min_similarity"
                here = at_threshold(
                    pr["curve"], conf.min_inliers if length == 1 else conf.min_similarity, key
                )
                rule = f">= {conf.min_inliers}" + (
                    f", similarity >= {conf.min_similarity:g}" if length > 1 else ""
                )
                rows[f"{name}: {verifier} {rule}, sequence {length}"] = {
                    "revisits": pr["with_revisit"],
                    "loops": sum(c.loop for c in cands),
                    "precision": f"{here['precision']:.2f}",
                    "recall": f"{here['recall']:.3f}",
                    "recall at 100% precision": f"{pr['recall_at_100_precision']:.3f}",
                }
                print(name, verifier, length, rows[next(reversed(rows))], flush=True)
    table = {"columns": list(next(iter(rows.values()))), "rows": rows, "legend": "Loop closures. "}
    if getattr(args, "results", None):
        print(f"wrote {results.save(args.results, table)}")
    print(
        results.render(
            {**table, "bench": "loops", "commit": results.commit(), "date": "-", "machine": results.machine()}
        )
    )
    return rows
