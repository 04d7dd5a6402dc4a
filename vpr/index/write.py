"""Writing an index version: every file of it (codebooks, inverted file, global descriptors, local
features, the image table) and its manifest; shared by `vpr index` and `vpr compact`."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..bovw import InvertedFile, tfidf_vector
from . import store
from .encode import Codebooks


def image_rows(images, ids: list[int] | None = None) -> list[dict]:
    """SQLite rows of GeoImages with their ids (ascending; default: positions, a fresh index); absolute
    paths, so thumbnails and drawings work from any working directory."""
    return [
        {
            "id": i if ids is None else int(ids[i]),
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


def search_vectors(rows: list[dict], words: list[np.ndarray], ivf: InvertedFile, vectors: dict):
    """What a backend indexes (create / fold): ids, lat/lon [N, 2] NaN where unknown, the global
    descriptors per kind, and lazily the BoVW (words, unit weights) per image."""
    ids = np.array([r["id"] for r in rows], np.int64)
    bovw = (tfidf_vector(w, np.asarray(ivf.idf), ivf.sqrt_tf) for w in words)
    return ids, store.row_latlon(rows), vectors, bovw


def version_manifest(
    conf: dict,
    dataset: dict | None,
    counts: dict,
    backend: dict,
    vocabulary_from: str | None = None,
    netvlad_from: str | None = None,
    skipped: list[str] | None = None,
    **extra,
) -> dict:
    """The manifest of a version (store.publish adds format, version, packages and the file list);
    extra: what compaction records (compacted_from, folded_seq, next_id)."""
    return {
        "config": conf,
        "dataset": dataset,
        "vocabulary_from": vocabulary_from,
        "netvlad_from": netvlad_from,
        "counts": counts,
        "skipped": skipped or [],
        **extra,
        "backend": backend,
    }
