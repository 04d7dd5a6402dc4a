"""`python -m bench.run estimators`: the tie-break's robust estimator against cheaper ones, on the cached
indexes of `bench.run quality` (built once if missing).

The tie-break (vpr.tiebreak) fits a fundamental matrix with MAGSAC++ to each near-tie's XFeat matches and
moves the near-tie with the most inliers to the top. Its MAGSAC is most of a near-tie query's re-ranking
on the real sets, so this asks what a cheaper estimator would change. Each query is re-ranked once by
the product (`Retriever.rerank`); where the tie-break ran, its near-ties' matches are kept and every
estimator decides among them again (the same matches, only the fit differs), exactly as `tiebreak.pick`
decides. Table per set: for each estimator, the milliseconds of one fit (median over the set's pairs),
the queries whose tie-break decision differs from the default's, and R@1 of `fused` re-ranked.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
from tqdm import tqdm

from vpr.features.evidence import RANSAC
from vpr.features.xfeat import mutual_matches
from vpr.images import read_image
from vpr.index import Index
from vpr.rerank import PairCache
from vpr.retrieval import Retriever
from vpr.tiebreak import head_similarities, near_ties, pick
from vpr.verify import ransac

from .sweep import cached_sets, truth

Fit = Callable[[np.ndarray, np.ndarray, np.ndarray], int]  # (query pts, other pts, similarity) -> inliers
DEFAULT = "MAGSAC++ (default)"


def _best_first(p0: np.ndarray, p1: np.ndarray, sim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The matches in descending similarity (the order PROSAC samples in)."""
    order = np.argsort(-sim, kind="stable")
    return p0[order], p1[order]


def _magsac(iters: int = int(RANSAC.max_iters), by_similarity: bool = False) -> Fit:
    """The product's own fit (vpr.verify.ransac with the tie-break's options), at iters iterations;
    by_similarity: the matches best first."""
    conf = RANSAC if iters == RANSAC.max_iters else SimpleNamespace(**{**vars(RANSAC), "max_iters": iters})

    def fit(p0: np.ndarray, p1: np.ndarray, sim: np.ndarray) -> int:
        if by_similarity:
            p0, p1 = _best_first(p0, p1, sim)
        return ransac(p0, p1, np.stack([np.arange(len(p0))] * 2, axis=1), conf).num_inliers

    return fit


def _opencv(method: int) -> Fit:
    """A fundamental-matrix fit by another of OpenCV's estimators (vpr.verify.ransac is MAGSAC++ only) at
    the tie-break's threshold, confidence and iterations, the matches best first for PROSAC."""

    def fit(p0: np.ndarray, p1: np.ndarray, sim: np.ndarray) -> int:
        if len(p0) < 8:
            return 0
        if method == cv2.USAC_PROSAC:
            p0, p1 = _best_first(p0, p1, sim)
        args = (RANSAC.threshold_px, RANSAC.confidence, int(RANSAC.max_iters))
        try:
            model, mask = cv2.findFundamentalMat(np.float64(p0), np.float64(p1), method, *args)
        except cv2.error:
            return 0
        return 0 if model is None or mask is None or model.shape != (3, 3) else int(mask.sum())

    return fit


ESTIMATORS: dict[str, Fit] = {
    DEFAULT: _magsac(),
    "MAGSAC++, 1,000 iterations": _magsac(1000),
    "MAGSAC++, 500 iterations": _magsac(500),
    "MAGSAC++, best matches first": _magsac(by_similarity=True),
    "PROSAC": _opencv(cv2.USAC_PROSAC),
    "USAC_FAST": _opencv(cv2.USAC_FAST),
    "GC-RANSAC (USAC_ACCURATE)": _opencv(cv2.USAC_ACCURATE),
}


def near_tie_pairs(index: Index, qf, query_xfeat, order: list, conf: dict, spread) -> tuple[np.ndarray, list]:
    """(the near-ties' indices into the retrieval order's head, their (query pts, other pts, similarity)
    along the XFeat mutual matches), as the tie-break sees them; query_xfeat: the query's (kpts, desc)."""
    positions, sims, sigma = head_similarities(index, qf, order, conf, spread)
    ties = near_ties(np.asarray(sims, float), sigma, conf["margin_sigma"])
    kq, dq = query_xfeat
    pairs = []
    for i in ties.tolist():
        ko, do = index.xfeat_features(int(positions[i]))
        m = mutual_matches(dq, do)
        sim = (dq[m[:, 0]].astype(np.int32) * do[m[:, 1]]).sum(1)
        pairs.append((kq[m[:, 0]], ko[m[:, 1]], sim))
    return ties, pairs


def estimators_set(
    index: Index,
    ds,
    radius_m: float,
    estimators: dict[str, Fit],
    limit: int | None,
    options: dict | None = None,
) -> dict:
    """Per estimator: queries right at rank 1 (of those with a positive), decisions that differ from the
    first estimator's (the default), and the median milliseconds of one fit; with the tie-break's query
    and pair counts. options: query options over the index's recorded ones (vpr.options)."""
    r = Retriever(index, options)
    first = next(iter(estimators))
    conf = r.options.tiebreak
    queries, positives, ids = truth(index, ds, radius_m, limit)
    right, differ = dict.fromkeys(estimators, 0), dict.fromkeys(estimators, 0)
    fit_ms: dict[str, list[float]] = {name: [] for name in estimators}
    counted = tied = replayed_wrong = 0
    for q, pos in tqdm(list(zip(queries, positives)), desc=ds.name, unit="query"):
        if not len(pos):
            continue
        counted += 1
        right_ids = set(ids[pos].tolist())
        qf, _ = r.encode(read_image(q.path))
        found = r.shortlist(qf, "fused", 50)
        cache = PairCache()  # keeps the query's XFeat features when the tie-break extracts them
        done = r.rerank(qf, found, 50, cache)
        top = done.matches[0].pos if done.matches else -1
        if not any(m.xfeat_inliers is not None for m in done.matches):  # no tie-break: every estimator agrees
            for name in estimators:
                right[name] += int(top >= 0 and ids[top] in right_ids)
            continue
        tied += 1
        order = [SimpleNamespace(pos=int(p)) for p in found.positions]  # what the tie-break reorders
        ties, pairs = near_tie_pairs(index, qf, cache.query_xfeat, order, conf, found.learned_spread)
        picks = {}
        for name, fit in estimators.items():
            inliers = np.zeros(max(ties.tolist()) + 1, np.int64)
            for i, (p0, p1, sim) in zip(ties.tolist(), pairs):
                t0 = time.perf_counter()
                inliers[i] = fit(p0, p1, sim)
                fit_ms[name].append((time.perf_counter() - t0) * 1e3)
            moved = pick(inliers, ties, conf["min_inliers"])
            picks[name] = order[0 if moved is None else moved].pos
            right[name] += int(ids[picks[name]] in right_ids)
        replayed_wrong += int(picks[first] != top)  # the replay must reproduce the product's answer
        for name in estimators:
            differ[name] += int(picks[name] != picks[first])
    return {
        "queries": counted,
        "tie_break_queries": tied,
        "pairs": len(fit_ms[first]),
        "replay_differs_from_product": replayed_wrong,
        "estimators": {
            name: {
                "right_at_1": right[name],
                "decisions_changed": differ[name],
                "fit_ms_p50": round(float(np.median(fit_ms[name])), 2) if fit_ms[name] else None,
            }
            for name in estimators
        },
    }


def bench_estimators(args) -> dict:
    rows = {
        name: estimators_set(index, ds, radius, ESTIMATORS, args.limit)
        for name, index, ds, radius in cached_sets(args)
        if index.xfeat is not None
    }
    print(table(rows))
    (Path(args.work) / "quality" / "estimators.json").write_text(json.dumps(rows, indent=2))
    return rows


def table(rows: dict) -> str:
    """Markdown: one row per set and estimator: fit ms, decisions changed, R@1."""
    lines = [
        "| set (queries, tie-break queries, pairs) | estimator | ms a fit (p50) | decisions changed | R@1 % |",
        "|---|---|---|---|---|",
    ]
    for name, row in rows.items():
        head = f"{name} ({row['queries']}, {row['tie_break_queries']}, {row['pairs']})"
        for est, e in row["estimators"].items():
            r1 = 100.0 * e["right_at_1"] / max(row["queries"], 1)
            ms = "-" if e["fit_ms_p50"] is None else f"{e['fit_ms_p50']:.2f}"
            lines.append(f"| {head} | {est} | {ms} | {e['decisions_changed']} | {r1:.1f} |")
            head = ""
    for name, row in rows.items():  # the replay decides as the product did, or the table means nothing
        if row["replay_differs_from_product"]:
            lines.append(
                f"\n{name}: the default's replay differs from the product on "
                f"{row['replay_differs_from_product']} queries"
            )
    return "\n".join(lines)
