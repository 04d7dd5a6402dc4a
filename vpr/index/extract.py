"""The per-image work of indexing, on an engine (process pool or Ray): decode once, extract the local
features, each model kind's global descriptor (vpr.kinds) and XFeat's (one `ImageFeatures` per image),
then encode words and VLAD; cached in chunks for resume."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import faiss
import numpy as np
from tqdm import tqdm

from ..errors import VprError
from ..features.base import empty_desc
from ..images import read_image
from ..log import logger
from ..ragged import Ragged, pack
from .encode import Codebooks, encode, extract_local, make_extractor
from .record import NO_XFEAT, ExtractionFailure, ImageFeatures

CHUNK = 32
_worker: dict = {}


def _single_thread() -> None:
    """One thread per worker process: OpenMP/OpenCV pools in every worker oversubscribe the cores."""
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)


def _init_extract(features_conf: dict, models: dict | None = None, xfeat: dict | None = None) -> None:
    _single_thread()
    _worker["extractor"] = make_extractor(features_conf)
    _worker["models"], _worker["xfeat"] = {}, None
    if models:
        from ..learned import LearnedEncoder

        _worker["models"] = {
            kind: LearnedEncoder(path, threads=1, colour=colour) for kind, (path, colour) in models.items()
        }
    if xfeat is not None:
        from ..features.xfeat import XFeatExtractor

        _worker["xfeat"] = XFeatExtractor(xfeat["model"], xfeat["long_side"], xfeat["max_keypoints"], 1)


def _extract_chunk(paths: list[str]) -> list[ImageFeatures | ExtractionFailure]:
    """Each image's features from one decode, or the failure that says why it cannot be read."""
    out: list[ImageFeatures | ExtractionFailure] = []
    for p in paths:
        try:
            img = read_image(p)
            kpts, desc = extract_local(_worker["extractor"], img)
            descriptors = {kind: enc([img])[0] for kind, enc in _worker["models"].items()}
            xfeat = _worker["xfeat"](img) if _worker["xfeat"] is not None else None
            out.append(ImageFeatures(kpts, desc, descriptors, xfeat))
        except VprError as exc:
            out.append(ExtractionFailure(p, str(exc)))
    return out


def run_jobs(engine, fn, init, init_args, jobs: list, desc: str, unit_counts: list[int]):
    """Yield fn(job) results in order on the engine, with a progress bar."""
    with tqdm(total=sum(unit_counts), desc=desc, unit="img") as bar:
        for res, n in zip(engine.map(fn, init, init_args, jobs), unit_counts):
            bar.update(n)  # before the yield: a consumer that stops after the last result still sees 100%
            yield res


def extract_features(
    paths: list[Path],
    features_conf: dict,
    work: Path,
    engine,
    models: dict | None = None,
    xfeat: dict | None = None,
) -> list[ImageFeatures | ExtractionFailure]:
    """Each image's ImageFeatures (local features; each model kind's descriptor with models, {kind: (ONNX
    model, colour)} fed by the same decode; XFeat's with xfeat, {model, long_side, max_keypoints}), or
    its ExtractionFailure; chunks already in work/ are reused (resume)."""
    work.mkdir(parents=True, exist_ok=True)
    chunks = [paths[i : i + CHUNK] for i in range(0, len(paths), CHUNK)]
    todo = [i for i in range(len(chunks)) if not (work / f"chunk_{i:06d}.npz").is_file()]
    if len(todo) < len(chunks):
        logger.info(
            "resuming: %d of %d feature chunks already extracted in %s",
            len(chunks) - len(todo),
            len(chunks),
            work,
        )
    jobs = [[str(p) for p in chunks[i]] for i in todo]
    init_args = (features_conf, {k: (str(m), c) for k, (m, c) in (models or {}).items()}, xfeat)
    results = run_jobs(
        engine, _extract_chunk, _init_extract, init_args, jobs, "extract", [len(j) for j in jobs]
    )
    empty = empty_desc(make_extractor(features_conf))  # what a chunk of no readable image stores
    for i, res in zip(todo, results):
        _save_chunk(work / f"chunk_{i:06d}.npz", res, empty)
    out = []
    for i, chunk in enumerate(chunks):
        out += _load_chunk(work / f"chunk_{i:06d}.npz", [str(p) for p in chunk])
    return out


def _save_chunk(path: Path, res: list[ImageFeatures | ExtractionFailure], empty: np.ndarray) -> None:
    """A chunk's records as ragged arrays (one row range per readable image) and the failures' reasons."""
    ok = [r for r in res if isinstance(r, ImageFeatures)]
    errors = json.dumps([r.reason if isinstance(r, ExtractionFailure) else "" for r in res])
    arrays = {"errors": np.array(errors)}
    arrays["offsets"], arrays["kpts"] = pack([r.kpts for r in ok], np.zeros((0, 4), np.float32))
    arrays["desc"] = pack([r.desc for r in ok], empty)[1]
    for kind in ok[0].descriptors if ok else ():
        arrays[f"global_{kind}"] = np.stack([r.descriptors[kind] for r in ok])
    if ok and all(r.xfeat is not None for r in ok):
        arrays["xoffsets"], arrays["xkpts"] = pack([r.xfeat[0] for r in ok], NO_XFEAT[0])
        arrays["xdesc"] = pack([r.xfeat[1] for r in ok], NO_XFEAT[1])[1]
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _load_chunk(path: Path, paths: list[str]) -> list[ImageFeatures | ExtractionFailure]:
    with np.load(path, allow_pickle=False) as z:
        a = {n: z[n] for n in z.files}
    errors = json.loads(str(a["errors"]))
    kpts, desc = Ragged(a["offsets"], a["kpts"]), Ragged(a["offsets"], a["desc"])
    xfeat = (
        (Ragged(a["xoffsets"], a["xkpts"]), Ragged(a["xoffsets"], a["xdesc"])) if "xoffsets" in a else None
    )
    out: list[ImageFeatures | ExtractionFailure] = []
    k = 0
    for p, err in zip(paths, errors):
        if err:
            out.append(ExtractionFailure(p, err))
            continue
        descriptors = {n[len("global_") :]: v[k] for n, v in a.items() if n.startswith("global_")}
        x = (xfeat[0][k], xfeat[1][k]) if xfeat is not None else None
        out.append(ImageFeatures(kpts[k], desc[k], descriptors, x))
        k += 1
    return out


def _init_encode(arrays: dict) -> None:
    _single_thread()
    _worker["books"] = Codebooks.from_arrays(arrays)


def _encode_chunk(items: list) -> list:
    return [(e.words, e.vlad) for e in (encode(k, d, _worker["books"]) for k, d in items)]


def encode_all(engine, records: list[ImageFeatures], books: Codebooks) -> list[tuple[np.ndarray, np.ndarray]]:
    """(words, raw VLAD before PCA) of every record's local features, in order, on the engine."""
    items = [(r.kpts, r.desc) for r in records]
    jobs = [items[i : i + CHUNK] for i in range(0, len(items), CHUNK)]
    out = []
    for res in run_jobs(
        engine, _encode_chunk, _init_encode, (books.arrays(),), jobs, "encode", [len(j) for j in jobs]
    ):
        out += res
    return out


def work_key(conf: dict, models: dict | None) -> list:
    """What the cached per-image work depends on: the local features, the model kinds' models and colour
    ({kind: (model, colour)}), XFeat's extraction (never a query option: trying another tie-break margin
    re-extracts nothing; nor the faiss options)."""
    return [conf["features"], {k: [str(m), c] for k, (m, c) in (models or {}).items()}, conf["xfeat"]]


def work_dir(out: Path, paths: list[Path], key) -> Path:
    key = hashlib.sha256(json.dumps([key, [str(p) for p in paths]]).encode()).hexdigest()[:16]
    return out / f".work-{key}"
