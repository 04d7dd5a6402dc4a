"""`vpr index`: dataset -> versioned index. The steps live beside it: per-image work in `extract`,
codebooks in `vocabulary`, files and manifest in `write`; this module runs them in order."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import config
from ..backends import get_backend
from ..colmap import read_model
from ..datasets import Dataset
from ..errors import DatasetError, VprIndexError, require_folder
from ..log import logger
from ..parallel import make_engine
from ..vlad import PCAWhitening
from . import store
from .extract import encode_all, extract_features, work_dir, work_key
from .live import writer_lock
from .models import global_models, xfeat_options
from .record import ExtractionFailure, ImageFeatures
from .scene import attach as attach_scene
from .vocabulary import load_vocabulary, train_codebooks
from .wal import LiveLog
from .write import Models, image_rows, search_vectors, version_manifest, write_version


def main(
    conf: dict,
    dataset: Dataset,
    out: Path,
    vocabulary: Path | None = None,
    workers: int | None = None,
    model: Path | None = None,
    engine: str = "local",
    address: str | None = None,
    force: bool = False,
    preset: str | None = None,
    discard_changes: bool = False,
    sfm: Path | None = None,
) -> Path:
    """Index dataset's database images into a new version of the index at out; returns the version dir.
    The learned descriptor is the default model's (vpr.models), or model's (an ONNX file of `vpr export`),
    unless conf's `learned.enabled` is false. engine `local` runs
    the per-image work (extraction, encoding, the learned descriptor) on a process pool, `ray` as Ray actor calls on a
    cluster (address) or a local Ray instance; both write the same index. When the current version
    already indexes the same images (paths, sizes, times, positions) with the same configuration and
    models, nothing is done and it is returned, unless force. preset: the name conf came from, recorded.
    The build holds the index's writer lock (refused while `vpr serve` or another writer has it). Onto an
    index with live changes no version holds it refuses, unless discard_changes; a new version keeps the
    ids of the images it already indexed (by path) and never hands out an id or a log sequence number
    that the index used before (Lineage). sfm: a COLMAP model of the database images (`--sfm`): their
    poses and their keypoints' 3D points are kept for pose queries (vpr.index.scene)."""
    out = Path(out)
    if not dataset.database:
        raise DatasetError(f"{dataset.name}: no database images to index")
    config.validate(conf)
    require_folder(out, "--out")
    refuse_out_inside(dataset, out)
    backend = get_backend(conf["backend"])  # an unknown name or an unreachable engine fails before any work
    backend.preflight(conf, out)
    models, conf, about = global_models(conf, model, dataset.database)
    scene_model = read_model(sfm) if sfm is not None else None  # a bad model fails before any work
    inputs = inputs_key(conf, dataset, vocabulary, [m for m, _ in models.values()], sfm)
    with writer_lock(out, "vpr index", new=True):
        lineage = Lineage.of(out, discard_changes, dataset.database)
        current = store.version_with_inputs(out, inputs)
        if current is not None and not force:
            logger.info(
                "%s is up to date: %s indexes the same images with the same configuration "
                "(--force builds anew)",
                out,
                current.name,
            )
            return current
        ids = lineage.assign(dataset.database)
        order = sorted(range(len(ids)), key=ids.__getitem__)  # a version's rows are in id order
        dataset = dataclasses.replace(dataset, database=[dataset.database[i] for i in order])
        ids = [ids[i] for i in order]
        runner = make_engine(engine, workers, address)
        try:
            record = {"inputs": inputs, "preset": preset, "model": about.get("learned"), **lineage.record()}
            record["models"] = about
            version = _build(
                conf, dataset, out, vocabulary, models, backend, runner, record, ids, scene_model
            )
        finally:
            runner.close()
        lineage.empty_log(out)
        return version


def _refuse_dropping(out: Path, version: Path, changes: dict, held: list[tuple[int, str]], database) -> None:
    """VprIndexError when a rebuild from database would drop additions that version holds (held: its
    (id, path) rows; made through the service or `vpr images`, then compacted) or bring back images
    removed from it."""
    paths = {str(Path(im.path).resolve()) for im in database}
    added = set(changes.get("added", []))
    dropped = sorted(i for i, p in held if i in added and (not p or str(Path(p).resolve()) not in paths))
    back = sorted(p for p in changes.get("removed_paths", []) if str(Path(p).resolve()) in paths)
    if dropped or back:
        example = f" (e.g. id {dropped[0]})" if dropped else f" (e.g. {back[0]})"
        raise VprIndexError(
            f"{out}: {version.name} holds {len(dropped)} addition(s) and {len(back)} removal(s) that the "
            f"dataset does not have{example}: a rebuild would drop those additions and bring the removed "
            "images back; add them to the dataset, or pass --discard-changes to rebuild without them"
        )


def refuse_out_inside(dataset: Dataset, out: Path) -> None:
    """An index written inside the dataset folder it indexes would be read back as dataset images by the
    next build (its added photos under live/images/): refused."""
    root = Path(dataset.root)
    if not root.is_dir() or dataset.format == "csv":
        return  # a manifest lists its images: nothing else in its folder is read
    if out.resolve().is_relative_to(root.resolve()):
        raise DatasetError(
            f"--out {out} is inside the dataset folder {root}: the next build would read the index's own "
            "files as images; put the index beside the dataset"
        )


@dataclass
class Lineage:
    """What a new version of an existing index carries on from it, so that no image id and no log
    sequence number is ever handed out twice: the ids of the images it already indexes (by resolved
    path; the same photo keeps its id across rebuilds), the next free id, and the last sequence number
    its write-ahead log used (recorded as the new version's folded_seq, so that no line written against
    an older version is ever replayed onto it)."""

    ids: dict[str, int] = field(default_factory=dict)
    next_id: int = 0
    folded_seq: int = 0
    log_lines: bool = False  # the log has lines, to be emptied once the new version is published

    @classmethod
    def of(cls, out: Path, discard_changes: bool, database=()) -> Lineage:
        """The lineage of the index at out (empty for a new one). Live changes that no version holds, and
        changes a compacted version holds that the dataset (database) does not, are refused with what to
        do, unless discard_changes."""
        if not store.is_index(out):
            return cls()
        ids, next_id, folded, changes, held = {}, 0, 0, {}, []
        try:
            version = store.current_version(out)
            manifest = json.loads((version / "manifest.json").read_text())
            table = store.ImageTable(version / "images.sqlite")
            try:
                for row in table:
                    ids.setdefault(row["path"], int(row["id"]))
                    held.append((int(row["id"]), row["path"]))
            finally:
                table.close()
            next_id = max([int(manifest.get("next_id", 0)), *(i + 1 for i in ids.values())])
            folded = int(manifest.get("folded_seq", 0))
            changes = manifest.get("changes") or {}
        except (VprIndexError, OSError, ValueError) as exc:
            logger.warning("%s: the current version is unreadable (%s); building a new one", out, exc)
            version = None
        log = LiveLog(out, folded)
        if not discard_changes:
            adds, removes, _ = log.unfolded()
            if adds or removes:
                raise VprIndexError(
                    f"{out} has {adds} addition(s) and {removes} removal(s) that no version holds yet: "
                    f"`vpr compact {out}` folds them into a version (a rebuild indexes only the dataset's "
                    "images), or pass --discard-changes to rebuild without them"
                )
        if not discard_changes and changes:
            _refuse_dropping(out, version, changes, held, database)
        seq, top_added = log.highest()
        has_lines = log.path.is_file() and log.path.stat().st_size > 0
        if has_lines and discard_changes:
            logger.warning("%s: discarding the live changes since %s (--discard-changes)", out, version)
        return cls(ids, max(next_id, top_added + 1), max(folded, seq), has_lines)

    def assign(self, images) -> list[int]:
        """An id per image: its id in the current version when it has one, else the next free id (which
        then moves on, so record() says what the new version hands out next)."""
        out, taken = [], set()
        for im in images:
            image_id = self.ids.get(str(Path(im.path).resolve()))
            if image_id is None or image_id in taken:  # a new image, or the same file listed twice
                image_id, self.next_id = self.next_id, self.next_id + 1
            taken.add(image_id)
            out.append(image_id)
        return out

    def record(self) -> dict:
        """What the new version's manifest carries on (read by Index: ids and sequence numbers go on)."""
        return {"folded_seq": self.folded_seq, "next_id": self.next_id}

    def empty_log(self, out: Path) -> None:
        """After publishing: the new version's folded_seq already makes every old line inert; drop them."""
        if self.log_lines:
            log = LiveLog(out, self.folded_seq)
            log.reset()
            shutil.rmtree(log.dir / "feats", ignore_errors=True)


def inputs_key(
    conf: dict, dataset: Dataset, vocabulary: Path | None, models: list[Path], sfm: Path | None = None
) -> str:
    """A digest of everything a version is computed from: configuration, reused vocabulary, model files,
    scene model (its images file), and every database image (path, size, modification time, position,
    place)."""

    def stat(path: Path | None):
        if path is None or not Path(path).exists():
            return None
        st = Path(path).stat()
        return [str(Path(path).resolve()), st.st_size, st.st_mtime_ns]

    images = [
        [stat(im.path), im.lat, im.lon, im.easting, im.northing, im.zone, im.heading, im.place]
        for im in dataset.database
    ]
    scene = [stat(f) for f in sorted(Path(sfm).glob("images.*"))] if sfm is not None else None
    text = json.dumps(
        [conf, stat(vocabulary and store.current_version(vocabulary)), [stat(m) for m in models], images]
    )
    if scene is not None:
        text += json.dumps(scene)
    return hashlib.sha256(text.encode()).hexdigest()


def _build(
    conf, dataset, out: Path, vocabulary, models, backend, engine, record: dict, ids: list, scene_model=None
) -> Path:
    """models: {kind: (ONNX model, colour)} of the model kinds; ids: the database images' ids, in their
    (id) order."""
    images = dataset.database
    logger.info("indexing %r into %s (engine %s, %d workers)", dataset, out, engine.name, engine.workers)
    logger.debug("configuration %s", json.dumps(conf))
    work = work_dir(out, [im.path for im in images], work_key(conf, models))
    clock = _Stages()
    xfeat = xfeat_options(conf, models, images)
    feats = extract_features([im.path for im in images], conf["features"], work, engine, models, xfeat)
    clock("extract")
    kept, failed = _readable(dataset, feats)
    ids = [i for i, f in zip(ids, feats) if isinstance(f, ImageFeatures)]  # those of the readable images
    records = [f for _, f in kept]
    books = load_vocabulary(vocabulary) if vocabulary else train_codebooks([r.desc for r in records], conf)
    clock("vocabulary")
    encoded = encode_all(engine, records, books)
    if books.pca is None:
        books.pca = PCAWhitening.fit(np.stack([v for _, v in encoded]), conf["vlad"]["pca_dim"])
    vlad = books.pca(np.stack([v for _, v in encoded]))
    records = [r.encoded(w, v) for r, (w, _), v in zip(records, encoded, vlad)]
    clock("encode + PCA")
    if scene_model is not None:
        posed, record["scene"] = attach_scene(
            scene_model,
            [im.path for im, _ in kept],
            [r.kpts for r in records],
            conf["features"]["resize_max"],
        )
        records = [dataclasses.replace(r, scene=s) for r, s in zip(records, posed)]
        clock("scene")
    carried = Models(
        {kind: (model, {"colour": colour}) for kind, (model, colour) in models.items()},
        Path(xfeat["model"]) if xfeat else None,
        {k: xfeat[k] for k in ("long_side", "max_keypoints")} if xfeat else None,
    )
    calibration = _calibrate([im for im, _ in kept], records, xfeat)
    clock("calibration")
    provenance = {
        "calibration": calibration,
        "dataset": {"name": dataset.name, "format": dataset.format, "root": str(dataset.root)},
        "vocabulary_from": str(vocabulary) if vocabulary else None,
        "learned_from": str(models["learned"][0]) if "learned" in models else None,
        "skipped": [f.path for f in failed],
        **record,  # inputs (what the version was computed from), preset
    }
    rows = image_rows([im for im, _ in kept], ids)
    version = _publish(out, conf, books, rows, records, carried, backend, clock, provenance)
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


def _calibrate(images, records: list[ImageFeatures], xfeat: dict | None) -> dict | None:
    """Re-ranking's null on the index's own images (vpr.calibrate), said once in the log."""
    from ..calibrate import describe, measure
    from ..options import SHORTLIST
    from ..options import default_conf as query_default

    latlon = np.array(
        [[np.nan if im.lat is None else im.lat, np.nan if im.lon is None else im.lon] for im in images]
    )
    learned = [r.descriptors.get("learned") for r in records]
    with_xfeat = xfeat is not None and all(r.xfeat is not None for r in records)
    calibration = measure(
        len(records),
        latlon,
        [im.place for im in images],
        np.stack(learned).astype(np.float32) if learned and all(v is not None for v in learned) else None,
        lambda i: (records[i].kpts, records[i].words, records[i].desc),
        (lambda i: records[i].xfeat) if with_xfeat else None,
        xfeat["long_side"] if with_xfeat else None,
    )
    sig = query_default["significance"]
    tests = query_default["tiebreak"]["candidates"]
    logger.info("%s", describe(calibration, SHORTLIST, tests, sig["false_alarms"], sig["tiebreak"]))
    return calibration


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
    out, conf, books, rows, records: list[ImageFeatures], models: Models, backend, clock, provenance
) -> Path:
    """Write the version's files into a staging folder, let the backend index its vectors, publish;
    provenance: what the manifest records of the inputs (dataset, vocabulary_from, learned_from, skipped, ...)."""
    staging = store.staging_dir(out)
    try:
        ivf, vectors = write_version(staging, conf, books, rows, records, models)
        clock("write")
        section = backend.create(conf, out, staging, *search_vectors(rows, records, ivf, vectors))
        clock(f"{backend.name} index")
        counts = {
            "images": len(records),
            "skipped": len(provenance["skipped"]),
            "keypoints": int(sum(len(r.kpts) for r in records)),
            "bovw_words": books.bovw.size,
            "vlad_dim": int(books.pca.dim),
        }
        build_seconds = {k: round(v, 1) for k, v in clock.times.items()}  # per stage, as logged
        manifest = version_manifest(conf, counts, section, build_seconds=build_seconds, **provenance)
        return store.publish(out, staging, manifest)
    except BaseException:
        store.discard(staging)
        raise


def _readable(dataset, feats: list) -> tuple[list, list[ExtractionFailure]]:
    """([(image, features)] of the images that could be read, the failures of the others)."""
    failed = [f for f in feats if isinstance(f, ExtractionFailure)]
    for f in failed[:10]:
        logger.warning("skipped %s", f)
    kept = [(im, f) for im, f in zip(dataset.database, feats) if isinstance(f, ImageFeatures)]
    if not kept:
        raise DatasetError(f"{dataset.name}: none of the {len(dataset.database)} images could be read")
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
