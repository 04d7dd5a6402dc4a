"""The per-image work of indexing, on an engine (process pool or Ray): decode once, extract local
features and the learned global descriptor, then encode words and VLAD; cached in chunks for resume."""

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
from ..images import read_image
from ..log import logger
from .encode import Codebooks, encode, extract, make_extractor

CHUNK = 32
_worker: dict = {}


def _single_thread() -> None:
    """One thread per worker process: OpenMP/OpenCV pools in every worker oversubscribe the cores."""
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)


def _init_extract(
    features_conf: dict, model: str | None = None, colour: bool | None = None, xfeat: dict | None = None
) -> None:
    _single_thread()
    _worker["extractor"] = make_extractor(features_conf)
    _worker["netvlad"] = _worker["xfeat"] = None
    if model is not None:
        from ..netvlad import NetVLADEncoder

        _worker["netvlad"] = NetVLADEncoder(model, threads=1, colour=colour)
    if xfeat is not None:
        from ..features.xfeat import XFeatExtractor

        _worker["xfeat"] = XFeatExtractor(xfeat["model"], xfeat["long_side"], xfeat["max_keypoints"], 1)


def _extract_chunk(paths: list[str]) -> list[tuple | str]:
    """(kpts, desc uint8, global descriptor or None, XFeat (kpts, desc) or None) per image, from one
    decode; an error string if the image cannot be read."""
    out = []
    for p in paths:
        try:
            img = read_image(p)
            kpts, desc = extract(_worker["extractor"], img)
            g = _worker["netvlad"]([img])[0] if _worker["netvlad"] is not None else None
            x = _worker["xfeat"](img) if _worker["xfeat"] is not None else None
            out.append((kpts, desc, g, x))
        except VprError as exc:
            out.append(str(exc))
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
    model: Path | None = None,
    colour=None,
    xfeat: dict | None = None,
) -> list:
    """Per image (kpts, desc uint8, global descriptor or None, XFeat features or None) or an error
    string; chunks already in work/ are reused (resume). With model (an ONNX global-descriptor model) the
    same decode feeds the CNN, with xfeat ({model, long_side, max_keypoints}) XFeat."""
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
    init_args = (features_conf, None if model is None else str(model), colour, xfeat)
    results = run_jobs(
        engine, _extract_chunk, _init_extract, init_args, jobs, "extract", [len(j) for j in jobs]
    )
    for i, res in zip(todo, results):
        _save_chunk(work / f"chunk_{i:06d}.npz", res)
    out = []
    for i in range(len(chunks)):
        out += _load_chunk(work / f"chunk_{i:06d}.npz")
    return out


def _save_chunk(path: Path, res: list) -> None:
    ok = [r for r in res if not isinstance(r, str)]
    counts = [len(r[0]) if not isinstance(r, str) else 0 for r in res]
    errors = json.dumps([r if isinstance(r, str) else "" for r in res])
    glob = [r[2] for r in ok if r[2] is not None]
    xf = [r[3] for r in ok if r[3] is not None]
    if xf and len(xf) == len(ok):
        extra = {
            "xcounts": np.array([len(k) for k, _ in xf], np.int64),
            "xkpts": np.concatenate([k for k, _ in xf]),
            "xdesc": np.concatenate([d for _, d in xf]),
        }
    else:
        extra = {}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        counts=np.array(counts, np.int64),
        errors=np.array(errors),
        kpts=np.concatenate([r[0] for r in ok]) if ok else np.zeros((0, 4), np.float32),
        desc=np.concatenate([r[1] for r in ok]) if ok else np.zeros((0, 128), np.uint8),
        **({"glob": np.stack(glob)} if glob and len(glob) == len(ok) else {}),
        **extra,
    )
    os.replace(tmp, path)


def _load_chunk(path: Path) -> list:
    with np.load(path, allow_pickle=False) as z:
        counts, errors, kpts, desc = z["counts"], json.loads(str(z["errors"])), z["kpts"], z["desc"]
        glob = z.get("glob", None)
        xf = [z[n] for n in ("xcounts", "xkpts", "xdesc")] if "xcounts" in z.files else None
    out, pos, k, xpos = [], 0, 0, 0
    for n, err in zip(counts, errors):
        if err:
            out.append(err)
            continue
        x = None
        if xf is not None:
            m = int(xf[0][k])
            x, xpos = (xf[1][xpos : xpos + m], xf[2][xpos : xpos + m]), xpos + m
        out.append((kpts[pos : pos + n], desc[pos : pos + n], None if glob is None else glob[k], x))
        pos += n
        k += 1
    return out


def _init_encode(arrays: dict) -> None:
    _single_thread()
    _worker["books"] = Codebooks.from_arrays(arrays)


def _encode_chunk(items: list) -> list:
    return [(e.words, e.vlad) for e in (encode(k, d, _worker["books"]) for k, d in items)]


def encode_all(engine, items: list, books: Codebooks) -> list:
    """(words, VLAD) of every (kpts, desc uint8) item, in order, on the engine."""
    jobs = [items[i : i + CHUNK] for i in range(0, len(items), CHUNK)]
    out = []
    for res in run_jobs(
        engine, _encode_chunk, _init_encode, (books.arrays(),), jobs, "encode", [len(j) for j in jobs]
    ):
        out += res
    return out


def work_key(conf: dict, model: Path | None) -> list:
    """What the cached per-image work depends on: the local features, the learned descriptor, XFeat's."""
    return [conf["features"], conf["global"], None if model is None else str(model), conf["tiebreak"]]


def work_dir(out: Path, paths: list[Path], key) -> Path:
    key = hashlib.sha256(json.dumps([key, [str(p) for p in paths]]).encode()).hexdigest()[:16]
    return out / f".work-{key}"
