"""`python -m bench.run query-xfeat`: the tie-break with the query's XFeat at a fraction of the index's XFeat
size, on the cached indexes of `bench.run quality` (built once if missing).

A near-tie query costs more than a clear one mostly by the query's own XFeat extraction (the database's
are in the index). A smaller query image would cost less; this asks what it would cost in answers. The
database side stays as indexed; the query's keypoints are scaled into the index's XFeat frame, so the
displacement evidence means the same. Table per set: R@1 of `fused` without re-ranking, then re-ranked
(the default rules) with the query's XFeat at each fraction, with the answers fixed and broken against
the retrieval order; and the query extraction's milliseconds at each fraction (median, one image at a
time, on this machine's cores).
"""

from __future__ import annotations

import time

import numpy as np

from vpr.features.xfeat import XFeatExtractor
from vpr.retrieval import Retriever

from . import results
from .rules import as_results, replay, table
from .sweep import cached_sets


def scaled(extractor: XFeatExtractor, frame: XFeatExtractor):
    """extractor's features with keypoints in frame's pixels (the index's XFeat frame)."""

    def extract(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kpts, desc = extractor(img)
        (w, h), (w1, h1) = extractor.frame_size(*img.shape[:2]), frame.frame_size(*img.shape[:2])
        return kpts * np.array([(w1 - 1) / max(w - 1, 1), (h1 - 1) / max(h - 1, 1)], np.float32), desc

    return extract


def query_xfeat_set(
    index, ds, radius_m: float, limit: int | None, fractions: list[float], options: dict | None = None
) -> dict:
    """One set's row; options: query options over the index's (a test forces near-ties with them)."""
    o = index.xfeat.options
    frame = index.xfeat.extractor()
    extractors = {
        f"query XFeat x{f:g}": XFeatExtractor(
            index.xfeat.folder / "model.onnx", max(32, round(o["long_side"] * f)), o["max_keypoints"]
        )
        for f in fractions
    }  # of 640 px (Nordland's index: 320)
    r = Retriever(index, options)
    ms: dict[str, list[float]] = {c: [] for c in extractors}

    def rerank_with(col: str):
        def rerank(qf, found):
            if len(ms[col]) < 20:  # the extraction alone, on the first queries
                t0 = time.perf_counter()
                extractors[col](qf.image)
                ms[col].append((time.perf_counter() - t0) * 1e3)
            index.xfeat._extractor = scaled(extractors[col], frame)
            return r.rerank(qf, found, 50)

        return rerank

    try:
        row = replay(index, ds, radius_m, limit, r, {col: rerank_with(col) for col in extractors})
    finally:
        index.xfeat._extractor = frame
    return {**row, "extract_ms": {c: round(float(np.median(v)), 1) for c, v in ms.items() if v}}


def bench_query_xfeat(args) -> dict:
    fractions = [float(f) for f in args.fractions.split(",")]
    rows = {
        ds.name: query_xfeat_set(index, ds, radius, args.limit, fractions)
        for _, index, ds, radius in cached_sets(args)
    }
    print(table(rows))
    print("\nquery XFeat ms (median of 20 images):")
    for name, row in rows.items():
        print(f"  {name}: " + ", ".join(f"{c} {v}" for c, v in row["extract_ms"].items()))
    if getattr(args, "results", None):
        out = as_results(rows)
        out["legend"] += (
            "The query's XFeat at a fraction of the index's (640 px; Nordland's 320), its keypoints scaled into the index's frame; its extraction ms (median of 20 images, this machine): "
            + "; ".join(
                f"{name} " + " / ".join(f"{v:g}" for v in row["extract_ms"].values())
                for name, row in rows.items()
            )
            + ". "
        )
        print(f"wrote {results.save(args.results, out)}")
    return rows
