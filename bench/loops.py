"""`python -m bench.run loops`: loop closures (vpr.loops) on two-pass streams, single frames against
sequences, with either verifier: the synthetic city's route driven twice (its database, then its
queries), `nordland_dev`'s second half, summer then winter (place labels, +-1 frame), described by the
default model and by one `vpr train` fitted on the first half, and Gardens Point's two passes (day, then
night). Per stream, verifier and sequence length: the loops reported at the default threshold, their
precision and recall, and recall at 100% precision (the number a pose graph needs)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.loops import at_threshold, detect, loops_conf, precision_recall, revisits, truth_kind
from vpr.traverse import load_traverse

from . import results
from .training import nordland_halves

LENGTHS = (1, 10, 20)


def _manifest(path: Path, rows: list[dict]) -> Path:
    """A CSV manifest of rows (path first), in stream order: its timestamp column is the row's number."""
    keys = [k for k in rows[0] if k != "path"]
    lines = [",".join(["path", *keys, "timestamp"])]
    lines += [",".join([str(r["path"]), *(str(r[k]) for k in keys), f"{i:06d}"]) for i, r in enumerate(rows)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def streams(data: Path, work: Path, trained: bool = True) -> dict[str, tuple[Path, int, int, Path | None]]:
    """name -> (folder or manifest, window, place tolerance, model or None) of each stream present: every
    real set that has a revisit (Nordland's halves each as two seasons, Lund's walk as two passes of
    alternate frames, Fordham's database then its day and night queries, Gardens Point's two passes),
    and the synthetic city's route driven twice."""
    city = work / "loops_city_40_11"
    if not (city / "images").is_dir():
        synth_main(SynthConfig(places=40, seed=11), city)
    out = {"synthetic city, route twice (80)": (city, 5, 0, None)}
    if (data / "nordland_dev").is_dir():
        first, second = nordland_halves(data)
        for half, part in (("1st", first), ("2nd", second)):
            rows = [{"path": im.path.resolve(), "place": im.place} for im in [*part.database, *part.queries]]
            stream = _manifest(work / f"nordland_{half}_half.csv", rows)  # summer's half, then winter's
            name = f"nordland_dev {half} half, summer then winter (1,788)"
            out[name] = (stream, 50, 1, None)
        if trained:
            name = "nordland_dev 2nd half, summer then winter (1,788), trained on the 1st half"
            out[name] = (work / "nordland_2nd_half.csv", 50, 1, trained_model(first, work))
    if (data / "gardens_point_sample").is_dir():
        out["gardens_point_sample day, then night (20)"] = (data / "gardens_point_sample", 5, 0, None)
    if (data / "lund").is_dir():
        from vpr.datasets import load_dataset

        walk = sorted(load_dataset(data / "lund").database, key=lambda im: im.path.name)
        passes = [*walk[0::2], *walk[1::2]]  # odd frames, then even ones: a second pass ~8 m aside
        rows = [{"path": im.path.resolve(), "lat": im.lat, "lon": im.lon} for im in passes]
        out["lund, alternate frames as two passes (29)"] = (_manifest(work / "lund.csv", rows), 3, 0, None)
    if (data / "fordham_places" / "manifest.csv").is_file():
        from vpr.datasets import load_dataset

        ds = load_dataset(data / "fordham_places" / "manifest.csv")
        rows = [{"path": im.path.resolve(), "place": im.place} for im in [*ds.database, *ds.queries]]
        name = "fordham_places, database then day and night queries (28)"
        out[name] = (_manifest(work / "fordham.csv", rows), 0, 0, None)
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
    if getattr(args, "holdout", False):
        return bench_loops_holdout(args)
    work = Path(args.work) / "loops"
    rows = {}
    for name, (folder, window, tolerance, model) in streams(Path(args.data), work).items():
        cache = work / f"{folder.stem}{'_' + model.stem if model else ''}.work"
        trav = load_traverse(folder, cache, 1, True, model=model)
        limits = trav.window_limits(window, None)
        truth = revisits(trav.images, truth_kind(trav.images), 25.0, tolerance)
        for verifier in ("rootsift", "xfeat-ransac", "xfeat"):
            for length in LENGTHS:
                conf = loops_conf(
                    {"window": window, "verifier": verifier, "sequence": length, "gate": "fixed"}
                )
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


STILL = 3.0  # grey levels: consecutive frames closer than this (mean absolute difference) did not move


def still_runs(images) -> np.ndarray:
    """A run number per frame (stream order): consecutive frames whose 64 x 32 grey images differ by less
    than STILL on average are one run, the camera standing still (Nordland's train in its stations: ~11%
    of each season's consecutive frames differ by < 1 grey level, the rest by ~25; its labels still name
    each frame a place of its own)."""
    import cv2

    grey = [
        cv2.resize(cv2.imread(str(im.path), cv2.IMREAD_GRAYSCALE), (64, 32)).astype(np.float32)
        for im in images
    ]
    moved = [np.abs(a - b).mean() >= STILL for a, b in itertools.pairwise(grey)]
    return np.r_[0, np.cumsum(moved)]


def merged(truth: list[set[int]], runs: np.ndarray) -> list[set[int]]:
    """The revisits with still runs as one place: a frame revisits every frame of the runs of the frames
    it revisits, and so does every frame of its own run."""
    members: dict[int, set[int]] = {}
    for i, r in enumerate(runs.tolist()):
        members.setdefault(r, set()).add(i)
    by_run: dict[int, set[int]] = {}
    for i, r in enumerate(runs.tolist()):
        by_run.setdefault(r, set()).update(j for t in truth[i] for j in members[int(runs[t])])
    return [by_run[int(r)] - members[int(r)] for r in runs.tolist()]


GRID = (3.0, 1.0, 0.3, 0.1)  # the false alarms a stream's geometric gate is tried at
MIN_PRECISION = 0.95  # a gate is a candidate only where its loops on the streams it is chosen on keep this
MIN_LOOPS = 10  # on every stream where it closes at least this many
# the sequence route's thresholds, decided the same way, each with the others at their defaults
SEQUENCE_GATES = {"min_similarity": (1.0, 1.5, 2.0, 3.0), "min_inliers": (10, 20, 40)}
# and those that change the shortlist itself (each value collects its own evidence)
SHORTLIST_GATES = {"sequence": (5, 10, 20), "contrast": (10, 25, 50)}


def _judge(cands, truth) -> tuple[int, int]:
    """(right loops, wrong loops)."""
    right = sum(c.loop and c.match in truth[c.query] for c in cands)
    return right, sum(c.loop for c in cands) - right


def choose(scores: dict[str, dict], names: list[str], grid=GRID) -> float | None:
    """The value (of grid: the false alarms by default) chosen on names' streams, each stream weighing the
    same: the one with the highest mean recall over them among those whose precision is at least
    MIN_PRECISION on every one of them with >= MIN_LOOPS loops (fewer tell nothing); None when none is
    (the fixed gate)."""
    best = None
    for fa in grid:
        cells = [scores[n][fa] for n in names]
        if any(r + w >= MIN_LOOPS and r / (r + w) < MIN_PRECISION for r, w, _ in cells):
            continue
        recall = sum(r / max(n, 1) for r, _, n in cells) / len(cells)
        if best is None or recall > best[1]:
            best = (fa, recall)
    return None if best is None else best[0]


def bench_loops_holdout(args) -> dict:
    """Leave-one-stream-out: each stream's gate (the false alarms geometry alone may close) chosen on the
    other streams and scored on it, beside the fixed gate (the rule before)."""
    from vpr.loops import collect, decide, precision_recall, stream_gate

    work = Path(args.work) / "loops"
    found = streams(Path(args.data), work, trained=(work / "nordland_1st_half.onnx").is_file())
    runs, scores = {}, {}
    others: dict[str, dict] = {
        key: {} for key in (*SEQUENCE_GATES, *SHORTLIST_GATES)
    }  # key -> stream -> value -> cell
    for name, (folder, window, tolerance, model) in found.items():
        cache = work / f"{folder.stem}{'_' + model.stem if model else ''}.work"
        trav = load_traverse(folder, cache, 1, True, model=model)
        limits = trav.window_limits(window, None)
        labels = revisits(trav.images, truth_kind(trav.images), 25.0, tolerance)
        truth = merged(labels, still_runs(trav.images))
        conf = loops_conf({"window": window})
        evidence = collect(trav.learned, trav.features, conf, limits=limits, progress=False)
        # the rule before (a730c2b): the sequence route alone, at 20 displacement matches
        fixed = decide(evidence, loops_conf({"window": window, "gate": "fixed", "min_inliers": 20}))
        gated = {}
        for fa in GRID:
            c = loops_conf({"window": window, "false_alarms": fa})
            gate = stream_gate(evidence, c)
            gated[fa] = (decide(evidence, c, gate), gate)
        n = sum(any(j < limits[e.query] for j in truth[e.query]) for e in evidence)
        scores[name] = {fa: (*_judge(gated[fa][0], truth), n) for fa in GRID}
        for key, values in SEQUENCE_GATES.items():
            others[key][name] = {
                v: (*_judge(decide(evidence, loops_conf({"window": window, key: v})), truth), n)
                for v in values
            }
        for key, values in SHORTLIST_GATES.items():
            others[key][name] = {}
            for v in values:
                c = loops_conf({"window": window, key: v})
                mine = evidence
                if v != getattr(conf, key):
                    mine = collect(trav.learned, trav.features, c, limits=limits, progress=False)
                others[key][name][v] = (*_judge(decide(mine, c), truth), n)
        # how much of the revisits geometry could tell: a right frame in the shortlist with >= 40 matches
        strong = sum(
            any(int(d) in truth[e.query] and n >= 40 for d, n in zip(e.top, e.counts))
            for e in evidence
            if any(j < limits[e.query] for j in truth[e.query])
        )
        runs[name] = (fixed, gated, truth, limits, strong, labels)
        print(name, {fa: scores[name][fa] for fa in GRID}, flush=True)
    rows = {}
    for name, (fixed, gated, truth, limits, strong, labels) in runs.items():
        fa = choose(scores, [n for n in runs if n != name])
        cands, gate = gated[fa] if fa is not None else (fixed, None)
        pr = precision_recall(cands, truth, limits, 10)
        right, wrong = _judge(cands, truth)
        f_right, f_wrong = _judge(fixed, truth)
        n = pr["with_revisit"]

        def cell(r, w, n=n):
            lo, hi = results.wilson(r, r + w)
            p = f"{r / (r + w):.3f} [{lo:.2f}, {hi:.2f}]" if r + w else "-"
            return f"{r + w} loops, precision {p}, recall {r / max(n, 1):.3f}"

        rows[name] = {
            "revisits": n,
            ">= 40 matches": f"{strong / max(n, 1):.2f}",
            "fixed gate (before)": cell(f_right, f_wrong),
            "chosen on the others": "fixed" if fa is None else f"false alarms {fa:g} (>= {gate.inliers:.0f})",
            "held out": cell(right, wrong)
            + (f" ({sum(c.route == 'geometry' for c in cands)} by geometry)" if gate else ""),
            "recall at 100% precision": f"{pr['recall_at_100_precision']:.3f}",
            "by the labels alone": "precision {:.3f}, {:.3f} before".format(
                *(_judge(c, labels)[0] / max(sum(x.loop for x in c), 1) for c in (cands, fixed))
            ),
        }
    table = {
        "columns": list(next(iter(rows.values()))),
        "rows": rows,
        "legend": "Loop closures' gate held out (sequences of 10, XFeat displacement, the default window "
        "per stream): each stream's false alarms chosen on the others, precision with its 95% Wilson "
        "interval, judged by the labels (or positions) with the frames of a still camera as one place "
        "(bench.loops.still_runs); `by the labels alone`: precision with every frame its own place; "
        "`>= 40 matches`: the revisits whose shortlist holds a right frame with >= 40 matches. ",
    }
    gates = sequence_gates_table(others, list(runs))
    if getattr(args, "results", None):
        print(f"wrote {results.save(args.results, table)}")
        print(f"wrote {results.save(args.results + '_gates', gates)}")
    for t in (gates, table):
        what = {
            "bench": "loops --holdout",
            "commit": results.commit(),
            "date": "-",
            "machine": results.machine(),
        }
        print(results.render({**t, **what}))
    return rows


def sequence_gates_table(others: dict, names: list[str]) -> dict:
    """Per stream and sequence threshold: the value the other streams chose, and its loops held out."""
    rows = {}
    for name in names:
        row = {}
        for key, values in {**SEQUENCE_GATES, **SHORTLIST_GATES}.items():
            v = choose(others[key], [n for n in names if n != name], values)
            if v is None:
                row[key] = "none keeps the precision"
                continue
            r, w, n = others[key][name][v]
            p = f"{r / (r + w):.3f}" if r + w else "-"
            row[key] = f"{v:g}: {r + w} loops, precision {p}, recall {r / max(n, 1):.3f}"
        rows[name] = row
    return {
        "columns": [*SEQUENCE_GATES, *SHORTLIST_GATES],
        "rows": rows,
        "legend": "The sequence route's thresholds and shape held out (defaults: similarity 2, 10 matches, "
        "sequences of 10 frames, contrast over 25; the stream's gate on): each stream's value chosen on the "
        "others by the same rule, and its loops there. ",
    }
