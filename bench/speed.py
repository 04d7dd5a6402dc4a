"""The speed benchmarks `python -m bench.run index|query|ann|all` run: indexing throughput and bytes per
image on a synthetic city, per-stage query latency, and faiss IVF-PQ against exact search."""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from vpr import ann, config, products
from vpr.cli.args import json_option, set_query_options
from vpr.datasets import load_dataset
from vpr.datasets.base import Dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.errors import VprError
from vpr.evaluation import memory_report
from vpr.images import decode_image
from vpr.index import Index, build
from vpr.kinds import model_kinds
from vpr.options import resolve
from vpr.retrieval import Retriever
from vpr.vlad import l2n

from .results import cpu_calibration


def _city(places: int, seed: int, root: Path) -> Path:
    city = root / f"city_{places}_{seed}"
    if (
        not (city / "images" / "test" / "queries").is_dir()
        or len(list((city / "images" / "test" / "queries").glob("*.jpg"))) < places
    ):
        synth_main(SynthConfig(places=places, seed=seed), city)
    return city


def bench_index(args) -> dict:
    city = _city(args.places, args.seed, Path(args.work))
    ds = load_dataset(city)
    # both traverses form the database: 2 images per place
    db = Dataset(ds.name, ds.format, ds.root, ds.database + ds.queries)
    given = json_option(getattr(args, "set", None), "--set") or {}
    tag = "_" + hashlib.sha1(json.dumps(given, sort_keys=True).encode()).hexdigest()[:8] if given else ""
    out = Path(args.work) / f"index_{len(db.database)}{tag}"
    conf = config.resolve(args.preset, given)
    # 32 images spread over the database, timed before and after the build: the machine's speed drifts
    # by up to a third within minutes, so one side alone can misjudge the limit by as much
    sample = [im.path for im in db.database[:: max(1, len(db.database) // 32)][:32]]
    before = calibrate(sample, conf, db.database)
    t0 = time.perf_counter()
    version = build.main(conf, db, out)
    wall = time.perf_counter() - t0
    after = calibrate(sample, conf, db.database)
    calibration = {k: (before[k] + after[k]) / 2 for k in before}
    index = Index.load(out)
    stages = json.loads((Path(version) / "manifest.json").read_text())["build_seconds"]
    cores = os.cpu_count() or 1
    # the machine's limit: every core extracting, each image costing one core what the calibration measured
    limit = cores * 1000 / sum(calibration.values())
    extract_rate = len(db.database) / stages["extract"]
    res = {
        "images": len(db.database),
        "wall_s": round(wall, 1),
        "images_per_s": round(len(db.database) / wall, 2),
        "cores": cores,
        "stages_s": stages,
        # this machine's speed while the benchmark ran: one core's time per image of each extraction step
        # with the preset's options (it varies by up to a third on the same machine), to compare runs
        "ms_per_image_one_core": {k: round(v, 1) for k, v in calibration.items()},
        "calibration_ms_before_after": [round(sum(before.values()), 1), round(sum(after.values()), 1)],
        "limit_images_per_s": round(limit, 2),
        "extract_images_per_s": round(extract_rate, 2),
        "extract_of_limit": round(extract_rate / limit, 3),
        "end_to_end_of_limit": round(len(db.database) / wall / limit, 3),
        "version": str(version),
        **memory_report(index),
    }
    return res


def calibrate(paths: list[Path], conf: dict, images) -> dict[str, float]:
    """One core's mean ms per image of each extraction step indexing runs (decode, local features, the
    learned descriptor, XFeat), in a single-threaded worker as indexing's own."""
    from vpr.index.extract import _init_extract
    from vpr.index.models import global_models, xfeat_options
    from vpr.parallel import process_pool

    models, conf, _ = global_models(conf, None, images)
    init = (conf["features"], {k: (str(m), c) for k, (m, c) in models.items()}, xfeat_options(conf, models))
    with process_pool(1, _init_extract, init) as pool:
        return pool.submit(_time_steps, [str(p) for p in paths]).result()


def _time_steps(paths: list[str]) -> dict[str, float]:
    from vpr.images import read_image
    from vpr.index.encode import extract_local
    from vpr.index.extract import _worker

    steps = {
        "decode": read_image,
        "local": lambda img: extract_local(_worker["extractor"], img),
        **{kind: (lambda img, enc=enc: enc([img])) for kind, enc in _worker["models"].items()},
        "xfeat": _worker["xfeat"],
    }
    images = [read_image(p) for p in paths]
    out = {}
    for name, step in steps.items():
        if step is None:
            continue
        inputs = paths if name == "decode" else images
        step(inputs[0])  # warm-up
        t0 = time.perf_counter()
        for x in inputs:
            step(x)
        out[name] = (time.perf_counter() - t0) / len(inputs) * 1e3
    return out


def _pcts(a) -> dict:
    a = np.asarray(a)
    return {"p50": round(float(np.percentile(a, 50)), 2), "p95": round(float(np.percentile(a, 95)), 2)}


def bench_query(args) -> dict:
    """Per-stage latency of each query; the re-ranking against the query's own features, and queries whose
    retrieval order had near-ties (the tie-break ran: XFeat of the query) against clear ones."""
    from vpr.retrieval import PairCache

    try:
        given = set_query_options(getattr(args, "set", None))
        resolve(given)  # a bad option fails here, before the index loads
    except VprError as exc:
        raise SystemExit(f"error: {exc}") from None
    queries = query_paths(args.queries, args.data)[: args.n]
    index = Index.load(args.index)
    before = cpu_calibration()
    out = {}
    for mode in args.modes.split(","):
        r = Retriever(index, {**given, "verification": {**given.get("verification", {}), "mode": mode}})
        stages: dict[str, list] = {}
        per_candidate, near_tie = [], []
        for q in queries:
            data = q.read_bytes()
            t0 = time.perf_counter()
            gray = decode_image(data)
            t_dec = (time.perf_counter() - t0) * 1e3
            qf, tim = r.encode(gray)
            t1 = time.perf_counter()
            r.shortlist(qf, "bovw", 50)
            t2 = time.perf_counter()
            r.shortlist(qf, "vlad", 50)
            t3 = time.perf_counter()
            found = r.shortlist(qf, "fused", 50)
            t4 = time.perf_counter()
            cache = PairCache()
            done = r.rerank(qf, found, 50, cache)
            t5 = time.perf_counter()
            row = {
                "decode+extract": t_dec + tim["extract"],
                "encode": tim["encode"],
                # every kind's network (learned, and lite1... when the index has them)
                "cnn": sum(tim.get(k, 0.0) for k in model_kinds()),
                "bovw": (t2 - t1) * 1e3,
                "vlad_ann": (t3 - t2) * 1e3,
                "fused_shortlist": (t4 - t3) * 1e3,
                "rerank_50": (t5 - t4) * 1e3,
                "of_which_tiebreak": done.tiebreak_ms,  # XFeat of the query and its near-ties, if any
            }
            row["features"] = row["decode+extract"] + row["encode"] + row["cnn"]
            row["total_fused_rerank"] = row["features"] + row["fused_shortlist"] + row["rerank_50"]
            for k, v in row.items():
                stages.setdefault(k, []).append(v)
            per_candidate.append(done.verify_ms / max(min(len(found), 50), 1))
            near_tie.append(cache.query_xfeat is not None)  # the query's XFeat ran: near-ties at the top
        total, ties = np.array(stages["total_fused_rerank"]), np.array(near_tie)
        split = {
            name: {"queries": int(sel.sum()), **(_pcts(total[sel]) if sel.any() else {})}
            for name, sel in (("clear", ~ties), ("near_tie", ties))
        }
        if ties.any() and (~ties).any():
            split["near_tie_over_clear_p50"] = round(
                float(np.median(total[ties]) / np.median(total[~ties])), 3
            )
        out[mode] = {
            "images": len(index),
            "queries": len(queries),
            "product_kernels": {d: products.kernel(d).name for d in products.DTYPES},
            "verification_mode": r.verify_conf.mode,
            "stages_ms": {k: _pcts(v) for k, v in stages.items()},
            "rerank_over_features_p50": round(
                float(np.median(stages["rerank_50"]) / np.median(stages["features"])), 3
            ),
            "total_ms": split,
            "verify_ms_per_candidate": _pcts(per_candidate),
        }
    out["calibration_ms_before_after"] = [before, cpu_calibration()]
    return out


def query_paths(queries: str, data: str) -> list[Path]:
    """The images of a folder, or the queries of one of bench.quality's sets named (e.g. nordland_dev:
    its second half's winter frames, those its quality index is evaluated on)."""
    from vpr.datasets.exif import list_images

    from .quality import dev_sets, swapped_sets

    if not Path(queries).is_dir():
        sets = dev_sets(Path(data))
        sets.update(swapped_sets(sets))
        if queries not in sets:
            raise SystemExit(f"{queries}: not a folder, nor one of the sets {sorted(sets)} under {data}")
        return [im.path for im in sets[queries][0].queries]
    return list_images(Path(queries))


def faiss_nprobe(index) -> int:
    import faiss

    ivf = faiss.try_extract_index_ivf(index)
    return int(ivf.nprobe) if ivf is not None else 0


def bench_ann(args) -> dict:
    rng = np.random.default_rng(0)
    d, rank = 256, 32
    basis = rng.normal(size=(rank, d)).astype(np.float32)

    def vectors(n):
        out = np.empty((n, d), np.float32)
        for i in range(0, n, 100_000):
            m = min(100_000, n - i)
            out[i : i + m] = l2n(
                rng.normal(size=(m, rank)).astype(np.float32) @ basis
                + 0.05 * rng.normal(size=(m, d)).astype(np.float32)
            )
        return out

    xb, xq = vectors(args.n), vectors(args.nq)
    _, Iref = ann.exact_search(xb, xq, 10)
    factory = ann.resolve_factory("auto", args.n, d) if args.factory == "auto" else args.factory
    res = {"n": args.n, "d": d, **_time_ann(xb, xq, Iref, factory, args.nprobe, 20)}
    if args.baseline:  # the previous default, timed in the same run: this machine's speed drifts
        res["baseline"] = _time_ann(xb, xq, Iref, f"IVF{faiss_nlist(factory)},PQ64", 256, 10)
    return res


def faiss_nlist(factory: str) -> int:
    return int(factory.split(",")[0][3:]) if factory.startswith("IVF") else 1


def _time_ann(xb, xq, Iref, factory: str, nprobe, factor: int) -> dict:
    t0 = time.perf_counter()
    index = ann.build(xb, factory, nprobe=nprobe if nprobe == "auto" else int(nprobe), train_max=160_000)
    res = {
        "factory": factory,
        "nprobe": faiss_nprobe(index),
        "refine_factor": factor,
        "build_s": round(time.perf_counter() - t0, 1),
        "bytes_per_vector": index.sa_code_size(),
    }
    for name, fn in (
        ("pq_only", lambda q: ann.search(index, q, 10)),
        ("pq_refined", lambda q: ann.search_refined(index, xb, q, 10, factor)),
    ):
        lat, found = [], []
        for q in range(len(xq)):
            t0 = time.perf_counter()
            _, I = fn(xq[q : q + 1])
            lat.append((time.perf_counter() - t0) * 1e3)
            found.append(len(set(I[0]) & set(Iref[q])) / 10)
        res[name] = {"latency_ms": _pcts(lat), "recall10_vs_exact": round(float(np.mean(found)), 4)}
    return res
