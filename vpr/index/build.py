"""`vpr index`: dataset -> versioned index. The steps live beside it: per-image work in `extract`,
codebooks in `vocabulary`, files and manifest in `write`; this module runs them in order."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np

from .. import config
from ..backends import get_backend
from ..datasets import Dataset
from ..errors import DatasetError, VprError, require_folder
from ..images import read_image
from ..log import logger
from ..parallel import make_engine
from ..tiebreak import XFeatFeatures
from ..vlad import PCAWhitening
from . import store
from .extract import encode_all, extract_features, work_dir, work_key
from .vocabulary import load_vocabulary, train_codebooks
from .write import image_rows, search_vectors, version_manifest, write_arrays, write_global


def main(
    conf: dict,
    dataset: Dataset,
    out: Path,
    vocabulary: Path | None = None,
    workers: int | None = None,
    netvlad: Path | None = None,
    engine: str = "local",
    address: str | None = None,
    force: bool = False,
    preset: str | None = None,
) -> Path:
    """Index dataset's database images into a new version of the index at out; returns the version dir.
    With netvlad (an exported ONNX model) the index also holds NetVLAD descriptors. engine `local` runs
    the per-image work (extraction, encoding, NetVLAD) on a process pool, `ray` as Ray actor calls on a
    cluster (address) or a local Ray instance; both write the same index. When the current version
    already indexes the same images (paths, sizes, times, positions) with the same configuration and
    models, nothing is done and it is returned, unless force. preset: the name conf came from, recorded."""
    if not dataset.database:
        raise DatasetError(f"{dataset.name}: no database images to index")
    config.validate(conf)
    require_folder(Path(out), "--out")
    backend = get_backend(conf["backend"])  # an unknown name or an unreachable engine fails before any work
    backend.preflight(conf, Path(out))
    model, conf = global_model(conf, netvlad, dataset.database)
    inputs = inputs_key(conf, dataset, vocabulary, model)
    current = store.version_with_inputs(Path(out), inputs)
    if current is not None and not force:
        logger.info(
            "%s is up to date: %s indexes the same images with the same configuration (--force builds anew)",
            out,
            current.name,
        )
        return current
    runner = make_engine(engine, workers, address)
    try:
        return _build(
            conf, dataset, Path(out), vocabulary, model, backend, runner, {"inputs": inputs, "preset": preset}
        )
    finally:
        runner.close()


def inputs_key(conf: dict, dataset: Dataset, vocabulary: Path | None, model: Path | None) -> str:
    """A digest of everything a version is computed from: configuration, reused vocabulary, model file,
    and every database image (path, size, modification time, position, place)."""

    def stat(path: Path | None):
        if path is None or not Path(path).exists():
            return None
        st = Path(path).stat()
        return [str(Path(path).resolve()), st.st_size, st.st_mtime_ns]

    images = [
        [stat(im.path), im.lat, im.lon, im.easting, im.northing, im.zone, im.heading, im.place]
        for im in dataset.database
    ]
    text = json.dumps([conf, stat(vocabulary and store.current_version(vocabulary)), stat(model), images])
    return hashlib.sha256(text.encode()).hexdigest()


def _build(conf, dataset, out: Path, vocabulary, model, backend, engine, record: dict) -> Path:
    images = dataset.database
    logger.info("indexing %r into %s (engine %s, %d workers)", dataset, out, engine.name, engine.workers)
    logger.debug("configuration %s", json.dumps(conf))
    work = work_dir(out, [im.path for im in images], work_key(conf, model))
    clock = _Stages()
    colour = conf["global"]["colour"] if model is not None else None
    xfeat = xfeat_options(conf, model)
    paths = [im.path for im in images]
    feats = extract_features(paths, conf["features"], work, engine, model, colour, xfeat)
    clock("extract")
    kept, failed = _readable(dataset, feats)
    books = load_vocabulary(vocabulary) if vocabulary else train_codebooks([f[1] for _, f in kept], conf)
    clock("vocabulary")
    encoded = encode_all(engine, [f[:2] for _, f in kept], books)
    if books.pca is None:
        books.pca = PCAWhitening.fit(np.stack([v for _, v in encoded]), conf["vlad"]["pca_dim"])
    clock("encode + PCA")
    version = _publish(
        out, conf, dataset, kept, failed, books, encoded, model, vocabulary, backend, clock, record, xfeat
    )
    shutil.rmtree(work, ignore_errors=True)
    logger.info(
        "published %s: %d images, %d skipped, in %.1f s (%.1f images/s; %s)%s",
        version,
        len(kept),
        len(failed) + dataset.skipped,
        clock.total,
        len(images) / max(clock.total, 1e-9),
        clock.summary(),
        _sized_to_data(conf, books),
    )
    return version


def _sized_to_data(conf: dict, books) -> str:
    """What the build made smaller than configured because the database is small, said once."""
    notes = []
    if books.bovw.size < conf["bovw"]["words"]:
        notes.append(
            f"a {books.bovw.size}-word vocabulary (of {conf['bovw']['words']}: too few features for more)"
        )
    if books.pca.dim < conf["vlad"]["pca_dim"]:
        notes.append(
            f"VLAD {books.pca.dim}-d (of {conf['vlad']['pca_dim']}: PCA needs more images than dimensions)"
        )
    return "; sized to the data: " + ", ".join(notes) if notes else ""


def _publish(
    out, conf, dataset, kept, failed, books, encoded, model, vocabulary, backend, clock, record, xfeat
) -> Path:
    """Write the version's files into a staging folder, let the backend index its vectors, publish.
    xfeat: the tie-break's extraction options (xfeat_options), or None."""
    staging = store.staging_dir(out)
    try:
        rows, words = image_rows([im for im, _ in kept]), [w for w, _ in encoded]
        kpts, desc = [f[0] for _, f in kept], [f[1] for _, f in kept]
        vectors = {"vlad": books.pca(np.stack([v for _, v in encoded]))}
        ivf = write_arrays(staging, conf, books, rows, kpts, desc, words, vectors["vlad"])
        if model is not None:
            vectors["netvlad"] = np.stack([f[2] for _, f in kept]).astype(np.float32)
            write_global(staging, "netvlad", vectors["netvlad"], model, {"colour": conf["global"]["colour"]})
        if xfeat is not None:
            opts = {k: xfeat[k] for k in ("long_side", "max_keypoints")}
            XFeatFeatures.write(staging / "xfeat", [f[3] for _, f in kept], Path(xfeat["model"]), opts)
        clock("write")
        section = backend.create(conf, out, staging, *search_vectors(rows, words, ivf, vectors))
        clock(f"{backend.name} index")
        counts = {
            "images": len(kept),
            "skipped": len(failed),
            "keypoints": int(sum(len(k) for k in kpts)),
            "bovw_words": books.bovw.size,
            "vlad_dim": int(books.pca.dim),
        }
        manifest = version_manifest(
            conf,
            {"name": dataset.name, "format": dataset.format, "root": str(dataset.root)},
            counts,
            section,
            vocabulary_from=str(vocabulary) if vocabulary else None,
            netvlad_from=str(model) if model else None,
            skipped=[str(p) for p, _ in failed],
            build_seconds={k: round(v, 1) for k, v in clock.times.items()},  # per stage, as logged
            **record,  # inputs (what the version was computed from), preset
        )
        return store.publish(out, staging, manifest)
    except BaseException:
        store.discard(staging)
        raise


def _readable(dataset, feats: list) -> tuple[list, list]:
    """([(image, features)] of the images that could be read, [(path, error)] of the others)."""
    images = dataset.database
    failed = [(im.path, f) for im, f in zip(images, feats) if isinstance(f, str)]
    for _, err in failed[:10]:
        logger.warning("skipped %s", err)
    kept = [(im, f) for im, f in zip(images, feats) if not isinstance(f, str)]
    if not kept:
        raise DatasetError(f"{dataset.name}: none of the {len(images)} images could be read")
    return kept, failed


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


def xfeat_options(conf: dict, model: Path | None) -> dict | None:
    """What the tie-break's XFeat extraction needs ({model, long_side, max_keypoints}), or None: the
    tie-break is off, or there is no learned descriptor whose near-ties it would break."""
    t = conf["tiebreak"]
    if not t["enabled"] or model is None:
        return None
    from ..models import xfeat_model

    return {"model": str(xfeat_model()), "long_side": t["long_side"], "max_keypoints": t["max_keypoints"]}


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
