"""`vpr eval`: recall@N per method and stage (exact, ann, rerank), PR/AUC, latency, memory, plots."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import geo, holdout
from .datasets import DEFAULT_RADIUS_M, Dataset, GeoImage, ground_truth
from .errors import VprError, require_folder
from .images import read_image
from .index import Index
from .log import logger
from .metrics import (
    RECALL_VALUES,
    auc_pr,
    correct_at,
    latency_summary,
    precision_recall,
    recall_at_full_precision,
    recall_at_n,
)
from .rerank import PairCache, verified_matches
from .retrieval import SHORTLIST, Retriever
from .sequence import rank_sequences, sequence_kind
from .shortlist import method_name, supported_methods

STAGE_NAMES = ("exact", "ann", "rerank")


@dataclass(frozen=True)
class EvalOptions:
    """What `vpr eval` measures: the methods (None: every method the index supports), recall@N values,
    the ground truth's radius, the shortlist re-ranked, whether to re-rank, the first `limit` queries only,
    the query options' overrides (vpr.options), whether queries may overlap the database or the training
    set, a sequence length L for the `sequence` stage, and a model of the queries' true poses (poses)."""

    methods: tuple[str, ...] | None = None
    recall_values: tuple[int, ...] = RECALL_VALUES
    radius_m: float = DEFAULT_RADIUS_M
    shortlist: int = SHORTLIST
    rerank: bool = True
    limit: int | None = None
    query: dict | None = None
    allow_overlap: bool = False
    sequence: int | None = None
    poses: Path | None = None  # a COLMAP model with the queries' true poses: pose queries are scored too


@dataclass
class MethodRun:
    """Per (method, stage): the ranked positions, top-1 confidence and latency of every query."""

    method: str
    stage: str
    ranked: list[np.ndarray] = field(default_factory=list)
    confidence: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    sequence_length: int | None = None


def index_images(index: Index) -> list[GeoImage]:
    """Every image of the index (live additions included) in position order."""
    return [GeoImage.from_row(r) for r in index.all_rows()]


def memory_report(index: Index) -> dict:
    """Bytes on disk per database image for each index component, and the total size."""
    groups: dict[str, int] = {}
    for rel, size in index.file_sizes().items():
        key = {"vlad/ann.faiss": "ann_index", "vlad/vectors.npy": "vlad_vectors"}.get(rel, rel.split("/")[0])
        groups[key] = groups.get(key, 0) + size
    n = max(len(index), 1)
    return {
        "index_bytes": sum(groups.values()),
        "bytes_per_image": {k: round(v / n, 1) for k, v in sorted(groups.items())},
    }


def _evaluate_query(
    retriever: Retriever, image, runs: dict, methods, depth: int, shortlist: int, rerank: bool
):
    """One query through every method and stage into runs: (its global descriptors for the sequence stage,
    its features, the last method's re-ranking or None)."""
    t0 = time.perf_counter()
    qf, _ = retriever.encode(image)
    encode_ms = (time.perf_counter() - t0) * 1e3
    descriptor = {kind: qf.vector(kind) for kind in retriever.index.kinds}
    cache = PairCache()  # the methods of one query verify each pair once
    done = None
    for method in methods:
        found = {}
        for stage in ("exact", "ann"):
            t0 = time.perf_counter()
            found[stage] = retriever.shortlist(qf, method, max(depth, shortlist), stage)
            run = runs[(method, stage)]
            run.latency_ms.append(encode_ms + (time.perf_counter() - t0) * 1e3)
            run.ranked.append(found[stage].positions[:depth])
            scores = found[stage].scores
            run.confidence.append(float(scores[0]) if len(scores) else -math.inf)
        if rerank:  # the index actually used (ann) is what the service re-ranks
            done = retriever.rerank(qf, found["ann"], shortlist, cache, method)
            run = runs[(method, "rerank")]
            run.latency_ms.append(runs[(method, "ann")].latency_ms[-1] + done.ms)
            run.ranked.append(np.array([m.pos for m in done.matches[:depth]], np.int64))
            run.confidence.append(float(done.matches[0].inliers or 0) if done.matches else -math.inf)
    return descriptor, qf, done


def main(index_path: Path, queries: Dataset, out: Path, options: EvalOptions | None = None, **fields) -> dict:
    """Evaluate the queries of a dataset against an index; writes the report files into out. options
    (or its fields by name): see EvalOptions. Queries that are database images, or images the index's
    learned descriptor was trained on, are refused (they would score themselves) unless allow_overlap.
    sequence L: also rank each query with the L-1 frames before it in its traverse (stage `sequence`,
    see vpr.sequence)."""
    o = dataclasses.replace(options or EvalOptions(), **fields)
    require_folder(Path(out), "--out")
    methods = tuple(dict.fromkeys(method_name(m) for m in o.methods)) if o.methods else None
    with Index.load(index_path) as index:
        return _evaluate(index, queries, out, dataclasses.replace(o, methods=methods))


def _evaluate(index, queries, out, o: EvalOptions) -> dict:
    methods = o.methods or supported_methods(index)
    retriever = Retriever(index, o.query)
    qims = (queries.queries or queries.database)[: o.limit]
    if not qims:
        raise VprError(f"{queries.name}: no query images")
    db_images = index_images(index)
    trained_on = index.learned.meta.get("trained_on", []) if index.learned is not None else []
    gt_set = Dataset(queries.name, queries.format, queries.root, db_images, qims, queries.place_tolerance)
    try:  # first: without ground truth nothing else about the queries matters
        positives = ground_truth(gt_set, o.radius_m)
    except ValueError as exc:
        raise VprError(f"cannot compute ground truth: {exc}") from None
    live = np.asarray(index.alive, bool)
    # a removed image is no positive (it can never be answered) and no overlap
    positives = [np.asarray(p, np.int64)[live[np.asarray(p, np.int64)]] for p in positives]
    truth = _pose_truth(index, qims, o.poses) if o.poses is not None else None
    alive = [im for im, keep in zip(db_images, live.tolist()) if keep]
    overlap = holdout.check(alive, qims, trained_on, o.allow_overlap)
    depth = max(o.recall_values)
    stages = STAGE_NAMES if o.rerank else STAGE_NAMES[:2]
    runs = {(m, s): MethodRun(m, s) for m in methods for s in stages}
    t_start = time.perf_counter()
    failed, descriptors, poses = _run_queries(
        retriever, qims, runs, methods, depth, o.shortlist, o.rerank, truth
    )
    if o.sequence:
        seq = _sequence_run(index, db_images, qims, descriptors, runs, o.sequence, depth)
        runs[(seq.method, seq.stage)] = seq
    wall_s = time.perf_counter() - t_start
    has_pos = np.array([len(p) > 0 for p in positives])
    results, curves = _results(runs, positives, has_pos, o.recall_values, len(qims))
    report = {
        "index": str(index.dir),
        "index_version": index.version,
        "queries": queries.name,
        "radius_m": o.radius_m,
        "ground_truth": "radius" if all(im.has_position for im in qims) else "place",
        "num_queries": len(qims),
        "database_images": len(alive),  # alive ones: what the queries are answered from
        "removed_images": len(db_images) - len(alive),
        "num_queries_without_positives": int((~has_pos).sum()),
        **overlap,
        "unreadable_queries": failed,
        "shortlist": o.shortlist,
        # the query options every query ran with (the index's recorded ones with this run's overrides)
        "query_options": {**retriever.options.conf, "verification": vars(retriever.options.verification)},
        "convention": "recall@N over queries with >= 1 positive; positives within radius_m (UTM metres) "
        "or sharing a place label; ties by lower database id; PR confidence = top-1 score "
        "(rerank: top-1 inliers), recall over all queries with positives",
        "throughput_qps": round(len(qims) / wall_s, 3),
        "memory": memory_report(index),
        "results": results,
    }
    if truth is not None:
        report["pose"] = _pose_report(poses, truth, o.poses)
    _write_outputs(out, report, runs, curves, positives, qims, index)
    logger.info("wrote evaluation of %d queries to %s", len(qims), out)
    return report


def _run_queries(retriever, qims, runs: dict, methods, depth: int, shortlist: int, rerank: bool, truth=None):
    """Every query through every method and stage into runs; (the errors of unreadable queries, each
    query's global descriptor for the sequence stage, with truth each query's (pose error, rotation error
    degrees, PnP inliers, ms) of the pose from the last run's ranking)."""
    failed, descriptors, poses = [], [], []
    for i, q in enumerate(tqdm(qims, desc="eval", unit="query")):
        try:
            image = read_image(q.path)
        except VprError as exc:
            failed.append(str(exc))
            image = np.zeros(
                (8, 8), np.uint8
            )  # no features: counted as a miss, as a real system would answer
        descriptor, qf, done = _evaluate_query(retriever, image, runs, methods, depth, shortlist, rerank)
        descriptors.append(descriptor)
        if truth is not None:  # from the last method's ranking, with its verification's matches
            ranked = list(runs.values())[-1].ranked[-1]
            known = verified_matches(done.matches, retriever.options) if done is not None else None
            poses.append(_pose_errors(retriever, image, qf, q.path, ranked, truth[i], known))
    return failed, descriptors, poses


def _pose_truth(index, qims, model_dir: Path) -> list:
    """Each query's true pose (vpr.colmap.ModelImage, None: not in the model), checked before any query."""
    from .colmap import read_model
    from .index.scene import by_name

    if index.scene is None:
        raise VprError(f"--poses: {index.root} was built without --sfm: no 3D model to compute poses against")
    model = read_model(model_dir)
    find = by_name(model)
    truth = [find(q.path) for q in qims]
    if not any(t is not None for t in truth):
        raise VprError(
            f"--poses {model_dir}: none of the {len(qims)} queries is in the model (matched by name)"
        )
    return truth


def _pose_errors(retriever, image, qf, path, ranked, gt, known) -> tuple[float, float, int, float] | None:
    """(centre error, rotation error in degrees, PnP inliers, ms) of the query's pose from the images
    ranked, NaN errors when it has none; None when the query is not in the model."""
    from .colmap import rotation_error_deg

    if gt is None:
        return None
    t0 = time.perf_counter()
    pose, _ = retriever.pose(qf, list(ranked), image.shape[:2], path, known=known)
    ms = (time.perf_counter() - t0) * 1e3
    if pose is None:
        return math.nan, math.nan, 0, ms
    return float(np.linalg.norm(pose.centre - gt.centre)), rotation_error_deg(pose.R, gt.R), pose.inliers, ms


def _pose_report(poses, truth, model_dir) -> dict:
    from .metrics import pose_recall

    err = [p for p in poses if p is not None]
    out = pose_recall([e[0] for e in err], [e[1] for e in err])
    out |= {
        "model": str(model_dir),
        "queries_in_model": len(err),
        "units": "the model's (metres in a metric or geo-registered model)",
        "latency_ms": latency_summary([e[3] for e in err]),
    }
    return out


def _sequence_run(index, db_images, qims, descriptors, runs: dict, length: int, depth: int) -> MethodRun:
    """The `sequence` stage (vpr.sequence) as a run; latency includes the query's own encoding."""
    kind = sequence_kind(index)
    run = MethodRun(f"{kind} x{length}", "sequence", sequence_length=length)
    encode_ms = runs[next(iter(runs))].latency_ms  # the first stage's latency includes the encoding
    run.ranked, run.confidence, run.latency_ms = rank_sequences(
        index, kind, db_images, qims, descriptors, length, depth, encode_ms
    )
    return run


def _results(runs: dict, positives, has_pos: np.ndarray, recall_values, num_queries: int):
    """(one result row per method and stage, the PR curve of each)."""
    results, curves = [], {}
    for (method, stage), run in runs.items():
        hits = correct_at(run.ranked, positives)
        top1 = hits[:, 0] if hits.shape[1] else np.zeros(num_queries, bool)
        p, r = curves[(method, stage)] = precision_recall(np.array(run.confidence)[has_pos], top1[has_pos])
        recall = recall_at_n(run.ranked, positives, recall_values)
        results.append(
            {
                "method": method,
                "stage": stage,
                "recall": {str(n): round(v, 4) for n, v in recall.items()},
                "auc_pr": round(auc_pr(p, r), 4),
                "recall_at_100p": round(recall_at_full_precision(p, r), 4),
                "latency_ms": latency_summary(run.latency_ms),
                **({"sequence_length": run.sequence_length} if run.sequence_length else {}),
            }
        )
    return results, curves


def _write_outputs(out: Path, report: dict, runs: dict, curves: dict, positives, qims, index: Index) -> None:
    from . import report as rep

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(report, indent=2))
    (out / "results.md").write_text(rep.markdown_table(report))
    rep.plot_recall(report, out / "recall.png")
    rep.plot_pr(curves, out / "pr.png")
    last = list(runs.values())[-1]
    _per_query_csv(out / "per_query.csv", runs, positives, qims, index)
    rep.failure_thumbnails(out / "failures", last, positives, qims, index)


def _per_query_csv(path: Path, runs: dict, positives, qims, index: Index, n: int = 5) -> None:
    """One row per query, method and stage: the image ids of its top n, their distances, hits."""
    latlon = index.latlon
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        head = ["query", "method", "stage", "num_positives", "top_ids", "top_distances_m", "correct_at_1"]
        w.writerow([*head, f"correct_at_{n}"])
        for run in runs.values():
            for q, ranked, p in zip(qims, run.ranked, positives):
                pos = ranked[:n]
                dists = ""
                if q.lat is not None and len(pos):
                    d = geo.haversine_m(q.lat, q.lon, latlon[pos, 0], latlon[pos, 1])
                    dists = " ".join(f"{x:.1f}" for x in d)
                hit = np.isin(pos, p)
                ids = " ".join(map(str, index.ids_of(pos).tolist()))
                w.writerow(
                    [q.name, run.method, run.stage, len(p), ids, dists, bool(hit[:1].any()), bool(hit.any())]
                )
