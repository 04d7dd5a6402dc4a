"""`vpr index`: dataset -> versioned index (features, vocabularies, BoVW inverted file, VLAD + PCA + faiss)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import faiss
import numpy as np
from tqdm import tqdm

from .. import config
from ..backends import get_backend
from ..bovw import InvertedFile
from ..datasets import Dataset
from ..errors import DatasetError, VprError, require_folder
from ..features.base import dequantize_desc
from ..images import read_image
from ..log import logger
from ..parallel import make_engine
from ..vlad import PCAWhitening
from ..vocab import TreeVocabulary, kmeans, tree_shape
from . import store
from .encode import Codebooks, encode, extract, make_extractor
from .live import bovw_vector

CHUNK = 32
_worker: dict = {}


def _single_thread() -> None:
    """One thread per worker process: OpenMP/OpenCV pools in every worker oversubscribe the cores."""
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)


def _init_extract(features_conf: dict, model: str | None = None, colour: bool | None = None) -> None:
    _single_thread()
    _worker["extractor"] = make_extractor(features_conf)
    if model is not None:
        from ..netvlad import NetVLADEncoder

        _worker["netvlad"] = NetVLADEncoder(model, threads=1, colour=colour)
    else:
        _worker["netvlad"] = None


def _extract_chunk(paths: list[str]) -> list[tuple | str]:
    """(kpts, desc uint8, global descriptor or None) per image, from one decode; an error string if the
    image cannot be read."""
    out = []
    for p in paths:
        try:
            img = read_image(p)
            kpts, desc = extract(_worker["extractor"], img)
            g = _worker["netvlad"]([img])[0] if _worker["netvlad"] is not None else None
            out.append((kpts, desc, g))
        except VprError as exc:
            out.append(str(exc))
    return out


def _run(engine, fn, init, init_args, jobs: list, desc: str, unit_counts: list[int]):
    """Yield fn(job) results in order on the engine, with a progress bar."""
    with tqdm(total=sum(unit_counts), desc=desc, unit="img") as bar:
        for res, n in zip(engine.map(fn, init, init_args, jobs), unit_counts):
            bar.update(n)  # before the yield: a consumer that stops after the last result still sees 100%
            yield res


def extract_features(
    paths: list[Path], features_conf: dict, work: Path, engine, model: Path | None = None, colour=None
) -> list:
    """Per image (kpts, desc uint8, global descriptor or None) or an error string; chunks already in work/
    are reused (resume). With model (an ONNX global-descriptor model) the same decode feeds the CNN."""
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
    init_args = (features_conf, None if model is None else str(model), colour)
    results = _run(engine, _extract_chunk, _init_extract, init_args, jobs, "extract", [len(j) for j in jobs])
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
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        counts=np.array(counts, np.int64),
        errors=np.array(errors),
        kpts=np.concatenate([r[0] for r in ok]) if ok else np.zeros((0, 4), np.float32),
        desc=np.concatenate([r[1] for r in ok]) if ok else np.zeros((0, 128), np.uint8),
        **({"glob": np.stack(glob)} if glob and len(glob) == len(ok) else {}),
    )
    os.replace(tmp, path)


def _load_chunk(path: Path) -> list:
    with np.load(path, allow_pickle=False) as z:
        counts, errors, kpts, desc = z["counts"], json.loads(str(z["errors"])), z["kpts"], z["desc"]
        glob = z.get("glob", None)
    out, pos, k = [], 0, 0
    for n, err in zip(counts, errors):
        if err:
            out.append(err)
            continue
        out.append((kpts[pos : pos + n], desc[pos : pos + n], None if glob is None else glob[k]))
        pos += n
        k += 1
    return out


def _sample(descs: list[np.ndarray], n_max: int, seed: int) -> np.ndarray:
    """n_max descriptors drawn at random (in random order, so any prefix is a fair sample too), gathered
    image by image: the database's descriptors are never concatenated."""
    offs = np.concatenate([[0], np.cumsum([len(d) for d in descs], dtype=np.int64)])
    pick = np.random.default_rng(seed).permutation(int(offs[-1]))[:n_max]
    owner = np.searchsorted(offs, pick, side="right") - 1
    out = np.empty((len(pick), descs[0].shape[1] if descs else 128), np.uint8)
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(descs) + 1))
    for i in np.nonzero(np.diff(bounds))[0]:
        rows = order[bounds[i] : bounds[i + 1]]
        out[rows] = descs[i][pick[rows] - offs[i]]
    return dequantize_desc(out)


def train_codebooks(descs: list[np.ndarray], conf: dict) -> Codebooks:
    """VLAD centroids and the BoVW tree from a sample of the database descriptors."""
    total = sum(len(d) for d in descs)
    vconf, bconf, seed = conf["vlad"], conf["bovw"], conf["seed"]
    if total < vconf["centroids"] * 4:
        raise DatasetError(
            f"only {total} local features in the database, too few to train "
            f"{vconf['centroids']} VLAD centroids; add images or pass --vocabulary"
        )
    centroids = kmeans(_sample(descs, vconf["train_max_descriptors"], seed), vconf["centroids"], 20, seed)
    k1, k2 = tree_shape(bconf["words"], min(total, bconf["train_max_descriptors"]))
    if k1 * k2 < bconf["words"]:
        logger.warning(
            "the database has %d features, too few for a %d-word vocabulary: training %d words "
            "instead; reuse a larger vocabulary with --vocabulary INDEX for better BoVW",
            total,
            bconf["words"],
            k1 * k2,
        )
    tree = TreeVocabulary.train(_sample(descs, bconf["train_max_descriptors"], seed + 1), k1, k2, seed=seed)
    return Codebooks(tree, centroids)


def _init_encode(arrays: dict) -> None:
    _single_thread()
    _worker["books"] = Codebooks.from_arrays(arrays)


def _encode_chunk(items: list) -> list:
    return [(e.words, e.vlad) for e in (encode(k, d, _worker["books"]) for k, d in items)]


def load_vocabulary(path: Path) -> Codebooks:
    """The codebooks of another index (its live version), to index a database too small to train its own."""
    version = store.current_version(path)
    store.load_manifest(version)
    names = ("bovw_top", "bovw_leaves", "vlad_centroids", "pca_mean", "pca_proj")
    arrays = {
        n: np.load(version / "vocab" / f"{n}.npy", allow_pickle=False)
        for n in names
        if (version / "vocab" / f"{n}.npy").is_file()
    }
    logger.info(
        "reusing the vocabulary of %s (%d BoVW words, %d VLAD centroids)",
        version,
        arrays["bovw_leaves"].shape[0] * arrays["bovw_leaves"].shape[1],
        len(arrays["vlad_centroids"]),
    )
    return Codebooks.from_arrays(arrays)


def work_key(conf: dict, model: Path | None) -> list:
    """What the cached per-image work depends on: the local features and the learned descriptor."""
    return [conf["features"], conf["global"], None if model is None else str(model)]


def _work_dir(out: Path, paths: list[Path], key) -> Path:
    key = hashlib.sha256(json.dumps([key, [str(p) for p in paths]]).encode()).hexdigest()[:16]
    return out / f".work-{key}"


def main(
    conf: dict,
    dataset: Dataset,
    out: Path,
    vocabulary: Path | None = None,
    workers: int | None = None,
    netvlad: Path | None = None,
    engine: str = "local",
    address: str | None = None,
) -> Path:
    """Index dataset's database images into a new version of the index at out; returns the version dir.
    With netvlad (an exported ONNX model) the index also holds NetVLAD descriptors. engine `local` runs
    the per-image work (extraction, encoding, NetVLAD) on a process pool, `ray` as Ray actor calls on a
    cluster (address) or a local Ray instance; both write the same index."""
    if not dataset.database:
        raise DatasetError(f"{dataset.name}: no database images to index")
    config.validate(conf)
    require_folder(Path(out), "--out")
    backend = get_backend(conf["backend"])  # an unknown name or an unreachable engine fails before any work
    backend.preflight(conf, Path(out))
    runner = make_engine(engine, workers, address)
    try:
        return _build(conf, dataset, Path(out), vocabulary, netvlad, backend, runner)
    finally:
        runner.close()


def _build(conf, dataset, out: Path, vocabulary, netvlad, backend, engine) -> Path:
    images = dataset.database
    logger.info(
        "indexing %r into %s with configuration %s (engine %s, %d workers)",
        dataset,
        out,
        json.dumps(conf),
        engine.name,
        engine.workers,
    )
    model, conf = global_model(conf, netvlad, images)
    work = _work_dir(out, [im.path for im in images], work_key(conf, model))
    clock = _Stages()
    colour = conf["global"]["colour"] if model is not None else None
    feats = extract_features([im.path for im in images], conf["features"], work, engine, model, colour)
    clock("extract")
    failed = [(im.path, f) for im, f in zip(images, feats) if isinstance(f, str)]
    for path, err in failed[:10]:
        logger.warning("skipped %s", err)
    kept = [(im, f) for im, f in zip(images, feats) if not isinstance(f, str)]
    if not kept:
        raise DatasetError(f"{dataset.name}: none of the {len(images)} images could be read")
    books = load_vocabulary(vocabulary) if vocabulary else train_codebooks([f[1] for _, f in kept], conf)
    clock("vocabulary")
    items = [f[:2] for _, f in kept]
    jobs = [items[i : i + CHUNK] for i in range(0, len(items), CHUNK)]
    encoded = []
    for res in _run(
        engine, _encode_chunk, _init_encode, (books.arrays(),), jobs, "encode", [len(j) for j in jobs]
    ):
        encoded += res
    vlads = np.stack([v for _, v in encoded])
    if books.pca is None:
        books.pca = PCAWhitening.fit(vlads, conf["vlad"]["pca_dim"])
    clock("encode + PCA")
    staging = store.staging_dir(out)
    try:
        rows = image_rows([im for im, _ in kept])
        words = [w for w, _ in encoded]
        vectors = {"vlad": books.pca(vlads)}
        ivf = write_arrays(
            staging,
            conf,
            books,
            rows,
            [f[0] for _, f in kept],
            [f[1] for _, f in kept],
            words,
            vectors["vlad"],
        )
        if model is not None:
            vectors["netvlad"] = np.stack([f[2] for _, f in kept]).astype(np.float32)
            write_global(staging, "netvlad", vectors["netvlad"], model, {"colour": colour})
        clock("write")
        ids, positions, bovw = search_vectors(rows, words, ivf)
        section = backend.create(conf, out, staging, ids, positions, vectors, bovw)
        clock(f"{backend.name} index")
        manifest = {
            "config": conf,
            "dataset": {"name": dataset.name, "format": dataset.format, "root": str(dataset.root)},
            "vocabulary_from": str(vocabulary) if vocabulary else None,
            "netvlad_from": str(model) if model else None,
            "counts": {
                "images": len(kept),
                "skipped": len(failed),
                "keypoints": int(sum(len(f[0]) for _, f in kept)),
                "bovw_words": books.bovw.size,
                "vlad_dim": int(books.pca.dim),
            },
            "skipped": [str(p) for p, _ in failed],
            "backend": section,
        }
        version = store.publish(out, staging, manifest)
    except BaseException:
        store.discard(staging)
        raise
    shutil.rmtree(work, ignore_errors=True)
    logger.info(
        "published %s: %d images, %d skipped, in %.1f s (%.1f images/s; %s)",
        version,
        len(kept),
        len(failed),
        clock.total,
        len(images) / max(clock.total, 1e-9),
        clock.summary(),
    )
    return version


class _Stages:
    """Wall time per build stage, for the log."""

    def __init__(self):
        self.t0 = self.last = time.perf_counter()
        self.times: dict[str, float] = {}

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.times[stage] = now - self.last
        self.last = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self.t0

    def summary(self) -> str:
        return ", ".join(f"{k} {v:.1f} s" for k, v in self.times.items())


def image_rows(images) -> list[dict]:
    """SQLite rows of GeoImages, ids = positions (a fresh index); absolute paths, so thumbnails and
    drawings work from any working directory."""
    return [
        {
            "id": i,
            **{k: v for k, v in asdict(im).items() if k != "path"},
            "path": str(im.path.resolve()),
            "name": im.name,
        }
        for i, im in enumerate(images)
    ]


def write_arrays(
    d: Path,
    conf: dict,
    books: Codebooks,
    rows: list[dict],
    kpts: list,
    desc: list | None,
    words: list,
    vectors: np.ndarray,
) -> InvertedFile:
    """Every file of a version but the manifest and the backend's: codebooks, inverted file, VLAD vectors,
    local features, rows. Returns the inverted file."""
    for name, arr in books.arrays().items():
        store.save_array(d / "vocab" / f"{name}.npy", arr)
    ivf = InvertedFile.build(words, books.bovw.size, conf["bovw"]["sqrt_tf"], conf["bovw"]["stop_fraction"])
    for name, arr in ivf.arrays().items():
        store.save_array(d / "bovw" / f"{name}.npy", arr)
    write_global(d, "vlad", vectors)
    counts = np.array([len(k) for k in kpts], np.int64)
    store.save_array(d / "local" / "offsets.npy", np.concatenate([[0], np.cumsum(counts)]))
    store.save_array(d / "local" / "kpts.npy", np.concatenate(kpts).astype(np.float32))
    store.save_array(d / "local" / "words.npy", np.concatenate(words).astype(np.int32))
    if conf["local"]["store_descriptors"] and desc is not None:
        store.save_array(d / "local" / "desc.npy", np.concatenate(desc))
    store.write_images_db(d / "images.sqlite", rows)
    return ivf


def write_global(
    d: Path, kind: str, vectors: np.ndarray, model: Path | None = None, encoder: dict | None = None
) -> None:
    """kind/vectors.npy (and, for netvlad, the ONNX model that makes the vectors and the encoder options
    it was run with); the backend indexes them."""
    store.save_array(d / kind / "vectors.npy", vectors)
    if model is not None:
        shutil.copyfile(model, d / kind / "model.onnx")
    if encoder is not None:
        (d / kind / "encoder.json").write_text(json.dumps(encoder))


def global_model(conf: dict, netvlad: Path | None, images) -> tuple[Path | None, dict]:
    """(the ONNX model of the learned descriptor or None, conf with its colour mode resolved)."""
    if netvlad is None and not conf["global"]["enabled"]:
        return None, conf
    from ..models import default_model
    from ..netvlad import NetVLADEncoder

    model = Path(netvlad) if netvlad is not None else default_model()
    enc = NetVLADEncoder(model)  # fails here, before any work, on a file that is not a model
    colour = conf["global"]["colour"]
    if colour == "auto":
        colour = enc.colour and not grey_database(images)
        if enc.colour and not colour:
            logger.info("the database images are greyscale: the learned descriptor sees grey queries too")
    conf = {**conf, "global": {"enabled": True, "colour": bool(colour)}}
    enc.colour = bool(colour)
    logger.info("learned descriptor: %s from %s", enc.describe(), model)
    return model, conf


def grey_database(images, sample: int = 16) -> bool:
    """Whether the database is greyscale, judged on up to sample images spread over it."""
    from ..netvlad import is_grey

    picks = images[:: max(1, len(images) // sample)][:sample]
    seen = []
    for im in picks:
        try:
            seen.append(is_grey(read_image(im.path)))
        except VprError:
            continue
    return bool(seen) and all(seen)


def search_vectors(rows: list[dict], words: list[np.ndarray], ivf: InvertedFile):
    """(ids, lat/lon [N, 2] NaN where unknown, lazy BoVW (words, unit weights) per image) for a backend."""
    ids = np.array([r["id"] for r in rows], np.int64)
    bovw = (bovw_vector(w, np.asarray(ivf.idf), ivf.sqrt_tf) for w in words)
    return ids, store.row_positions(rows), bovw
