"""The geometric tie-break: XFeat correspondences decide among the first candidates that the learned
descriptor cannot tell apart.

Neighbouring places of one street or corridor, and one place across day and night or seasons, get learned
similarities within a fraction of their spread; RootSIFT rarely verifies across those changes, XFeat
(Potje et al., CVPR 2024) does. Among the first `candidates` of the retrieval order, those whose learned
similarity is within `margin_sigma` standard deviations (of the similarities of the learned top 100) of
the top-1's are near-ties; the near-tie with the most XFeat inliers (MNN matches, MAGSAC fundamental
matrix at 2 px in 640-px images) becomes the top-1 if it has at least `min_inliers` and more than the top-1 has. A
candidate the learned descriptor clearly ranks lower is never promoted: XFeat also fits tens of inliers
on unrelated pairs of repeated structure (README, "Quality")."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import DEFAULT
from .features.xfeat import XFeatExtractor, mutual_matches
from .index import store
from .verify import ransac, verify_conf

SPREAD_DEPTH = 100  # the learned similarities whose spread scales the margin
RANSAC = verify_conf({"model": "fundamental", "threshold_px": 2.0})


@dataclass
class XFeatFeatures:
    """Every database image's XFeat keypoints and int8 descriptors, memory-mapped (INDEX/vNNNN/xfeat/), and
    the options ({long_side, max_keypoints}) they were extracted with."""

    offsets: np.ndarray
    kpts: np.ndarray  # [total, 2] float32
    desc: np.ndarray  # [total, 64] int8
    folder: Path
    options: dict
    _extractor: XFeatExtractor | None = field(default=None, repr=False)

    def extractor(self) -> XFeatExtractor:
        """The extractor these features were made with (the folder's model, the options), made on first use."""
        if self._extractor is None:
            o = self.options
            self._extractor = XFeatExtractor(self.folder / "model.onnx", o["long_side"], o["max_keypoints"])
        return self._extractor

    def get(self, pos: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = int(self.offsets[pos]), int(self.offsets[pos + 1])
        return np.asarray(self.kpts[a:b]), np.asarray(self.desc[a:b])

    @classmethod
    def load(cls, folder: Path) -> XFeatFeatures | None:
        if not (folder / "offsets.npy").is_file():
            return None
        arrays = (store.load_array(folder / f"{n}.npy", mmap=True) for n in ("offsets", "kpts", "desc"))
        return cls(*arrays, folder=folder, options=json.loads((folder / "extractor.json").read_text()))

    @staticmethod
    def write(folder: Path, feats: list[tuple[np.ndarray, np.ndarray]], model: Path, options: dict) -> None:
        """The arrays of feats (one (kpts, desc) per image, in position order), the model, the options."""
        counts = np.array([len(k) for k, _ in feats], np.int64)
        store.save_array(folder / "offsets.npy", np.concatenate([[0], np.cumsum(counts)]))
        store.save_array(
            folder / "kpts.npy",
            np.concatenate([k for k, _ in feats] or [np.zeros((0, 2))]).astype(np.float32),
        )
        store.save_array(
            folder / "desc.npy", np.concatenate([d for _, d in feats] or [np.zeros((0, 64))]).astype(np.int8)
        )
        shutil.copyfile(model, folder / "model.onnx")
        (folder / "extractor.json").write_text(json.dumps(options))


def near_ties(sims: np.ndarray, sigma: float, margin_sigma: float) -> np.ndarray:
    """Indices of the candidates whose learned similarity is within margin_sigma * sigma of the first's."""
    return np.flatnonzero(sims[0] - sims <= margin_sigma * sigma)


def pick(inliers: np.ndarray, ties: np.ndarray, min_inliers: int) -> int | None:
    """The near-tie to put first (an index into the candidates), or None: the order stands."""
    best = int(ties[np.argmax(inliers[ties])])  # the first of equal maxima: the better-retrieved one
    if best == 0 or inliers[best] < min_inliers or inliers[best] <= inliers[0]:
        return None
    return best


@dataclass
class TieBreakResult:
    moved: int | None  # the candidate index that became the top-1, or None
    inliers: dict[int, int]  # database position -> XFeat inliers, for the candidates matched


def tie_break(
    query: Callable[[], tuple[np.ndarray, np.ndarray]],
    positions: np.ndarray,
    sims: np.ndarray,
    sigma: float,
    features,
    margin_sigma: float = DEFAULT["tiebreak"]["margin_sigma"],
    min_inliers: int = DEFAULT["tiebreak"]["min_inliers"],
    cache: dict | None = None,
) -> TieBreakResult:
    """Decide among positions (the first candidates, retrieval order) with their learned similarities sims
    (sigma: their spread); features(pos) -> (kpts, desc) of a database image; query() -> the query's
    (kpts, desc), asked for only when there are near-ties; cache (("xfeat", pos) -> inliers) lets several
    shortlists of one query share the matching."""
    ties = near_ties(np.asarray(sims, float), sigma, margin_sigma)
    if len(ties) < 2:
        return TieBreakResult(None, {})
    q = query()
    inliers = np.zeros(len(positions), np.int64)
    cache = {} if cache is None else cache
    for i in ties.tolist():
        key = ("xfeat", int(positions[i]))
        if key not in cache:
            kpts, desc = features(int(positions[i]))
            cache[key] = ransac(q[0], kpts, mutual_matches(q[1], desc), RANSAC).num_inliers
        inliers[i] = cache[key]
    seen = {int(positions[i]): int(inliers[i]) for i in ties.tolist()}
    return TieBreakResult(pick(inliers, ties, min_inliers), seen)


def break_ties(index, qf, matches: list, conf: dict, cache: dict | None = None) -> float:
    """Reorder matches (retrieval order, no decisive verification) in place by the tie-break; sets each
    matched candidate's `xfeat_inliers`. Returns the milliseconds spent (query extraction included)."""
    t0 = time.perf_counter()
    head = matches[: conf["candidates"]]
    if len(head) < 2 or qf.netvlad is None:
        return 0.0
    # the spread of the query's SPREAD_DEPTH best learned similarities, whatever depth (or geographic
    # prior) the shortlist used, so the margin and the answer do not depend on them
    if qf.learned_scores is None or len(qf.learned_scores) < min(SPREAD_DEPTH, len(index)):
        qf.learned_scores = index.global_search("netvlad", qf.netvlad, SPREAD_DEPTH, "ann")[0]
    spread = float(np.std(qf.learned_scores[:SPREAD_DEPTH]))
    positions = np.array([m.pos for m in head], np.int64)
    sims = index.vectors("netvlad", positions) @ qf.netvlad

    def query() -> tuple[np.ndarray, np.ndarray]:
        if qf.xfeat is None:  # extracted once per query, and only when there are near-ties
            qf.xfeat = index.xfeat.extractor()(qf.image)
        return qf.xfeat

    res = tie_break(
        query, positions, sims, spread, index.xfeat_features, conf["margin_sigma"], conf["min_inliers"], cache
    )
    for m in head:
        m.xfeat_inliers = res.inliers.get(m.pos)
    if res.moved is not None:
        matches.insert(0, matches.pop(res.moved))
    return (time.perf_counter() - t0) * 1e3
