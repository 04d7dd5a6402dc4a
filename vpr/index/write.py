"""Writing an index version: every file of it (codebooks, inverted file, global descriptors, local
features, the image table) and its manifest; shared by `vpr index` and `vpr compact`."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..bovw import InvertedFile, tfidf_vector
from ..features.base import empty_desc
from ..kinds import stored
from ..ragged import pack
from . import scene, store
from .encode import Codebooks, make_extractor
from .record import ImageFeatures
from .xfeat import XFeatFeatures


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


@dataclass(frozen=True)
class Models:
    """The models a version carries beside its arrays: each model kind's ONNX file and the options it ran
    with ({kind: (model, {"colour": ...})}, vpr.kinds), XFeat's ONNX file and its extraction options
    (long_side, max_keypoints)."""

    descriptors: dict[str, tuple[Path, dict | None]] = field(default_factory=dict)
    xfeat: Path | None = None
    xfeat_options: dict | None = None


def write_version(
    d: Path, conf: dict, books: Codebooks, rows: list[dict], records: list[ImageFeatures], models: Models
) -> tuple[InvertedFile, dict[str, np.ndarray]]:
    """Every file of a version but the manifest and the backend's: codebooks, inverted file, the global
    descriptors of each kind, local and XFeat features, the image table; records (encoded, one per row)
    in position order. Returns the inverted file and the vectors per kind the backend indexes."""
    for name, arr in books.arrays().items():
        store.save_array(d / "vocab" / f"{name}.npy", arr)
    words = [r.words for r in records]
    ivf = InvertedFile.build(words, books.bovw.size, conf["bovw"]["sqrt_tf"], conf["bovw"]["stop_fraction"])
    for name, arr in ivf.arrays().items():
        store.save_array(d / "bovw" / f"{name}.npy", arr)
    vectors = {"vlad": np.stack([r.vlad for r in records]).astype(np.float32)}
    write_global(d, "vlad", vectors["vlad"])
    for kind, (model, encoder) in models.descriptors.items():
        vectors[kind] = np.stack([r.descriptors[kind] for r in records]).astype(np.float32)
        write_global(d, kind, vectors[kind], model, encoder)
    offsets, kpts = pack([r.kpts for r in records], np.zeros((0, 4), np.float32), np.float32)
    store.save_array(d / "local" / "offsets.npy", offsets)
    store.save_array(d / "local" / "kpts.npy", kpts)
    store.save_array(d / "local" / "words.npy", pack(words, np.zeros(0, np.int32), np.int32)[1])
    if conf["local"]["store_descriptors"] and all(r.desc is not None for r in records):
        store.save_array(
            d / "local" / "desc.npy",
            pack([r.desc for r in records], empty_desc(make_extractor(conf["features"])))[1],
        )
    if any(r.scene is not None for r in records):
        scene.write(d / scene.FOLDER, [r.scene for r in records], [len(r.kpts) for r in records])
    if models.xfeat is not None:
        XFeatFeatures.write(d / "xfeat", [r.xfeat for r in records], models.xfeat, models.xfeat_options)
    store.write_images_db(d / "images.sqlite", rows)
    return ivf, vectors


def write_global(
    d: Path, kind: str, vectors: np.ndarray, model: Path | None = None, encoder: dict | None = None
) -> None:
    """KIND/vectors.npy under the kind's stored name (and, for a model kind, the ONNX model that makes
    the vectors and the encoder options it was run with); the backend indexes them."""
    folder = d / stored(kind)
    store.save_array(folder / "vectors.npy", vectors)
    if model is not None:
        store.place_model(model, folder / "model.onnx")
    if encoder is not None:
        (folder / "encoder.json").write_text(json.dumps(encoder))


def search_vectors(rows: list[dict], records: list[ImageFeatures], ivf: InvertedFile, vectors: dict):
    """What a backend indexes (create / fold): ids, lat/lon [N, 2] NaN where unknown, the global
    descriptors per kind, and lazily the BoVW (words, unit weights) per image."""
    ids = np.array([r["id"] for r in rows], np.int64)
    bovw = (tfidf_vector(r.words, np.asarray(ivf.idf), ivf.sqrt_tf) for r in records)
    return ids, store.row_latlon(rows), vectors, bovw


def version_manifest(conf: dict, counts: dict, backend: dict, **provenance) -> dict:
    """The manifest of a version (store.publish adds format, version, packages and the file list);
    provenance: dataset, vocabulary_from, learned_from, skipped, and what compaction records
    (compacted_from, folded_seq, next_id)."""
    about = {"dataset": None, "vocabulary_from": None, "learned_from": None, "skipped": []} | provenance
    return {"config": conf, **about, "counts": counts, "backend": backend}
