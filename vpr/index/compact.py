"""`vpr compact`: fold live additions and removals into a new version (no feature re-extraction)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VprError
from ..kinds import stored
from ..log import logger
from . import store
from .live import writer_lock
from .loaded import Index
from .write import Models, search_vectors, version_manifest, write_version


def main(index_dir: Path) -> Path:
    """Publish a version holding the live images of index_dir (ids kept), then empty its log."""
    with writer_lock(Path(index_dir), "vpr compact"):
        return _compact(Path(index_dir))


@dataclass(frozen=True)
class Snapshot:
    """What a compaction folds: the index's state at one sequence number (taken under the writer's
    lock); changes logged after it stay in the log and are replayed on the new version."""

    seq: int
    keep: np.ndarray  # alive positions
    live_rows: tuple  # the additions' rows up to seq
    removed: frozenset  # removed ids up to seq
    next_id: int

    @classmethod
    def of(cls, index: Index) -> Snapshot:
        return cls(
            int(index.live.seq),
            np.nonzero(index.alive)[0].copy(),
            tuple(index.live.rows),
            frozenset(index.live.removed),
            index.next_id(),
        )


def _compact(index_dir: Path) -> Path:
    index = Index.load(index_dir)
    snap = Snapshot.of(index)
    if len(snap.keep) == 0:
        raise VprError(f"{index_dir}: every image was removed; nothing to compact")
    if snap.seq == int(index.manifest.get("folded_seq", 0)):
        logger.info("%s: no additions or removals to fold", index_dir)
        return index.dir
    version = fold(index, index_dir, snap)
    prune(index, snap)
    return version


def fold(index: Index, index_dir: Path, snap: Snapshot) -> Path:
    """Publish the snapshot of index as a new version of index_dir. Reads the loaded index only as it was
    at snap (positions below snap's, rows and removals up to it), so writers may go on meanwhile (the
    service's background compaction): what they log after snap.seq is replayed on the new version."""
    version = _publish(index, index_dir, snap)
    logger.info(
        "compacted %s into %s: %d images (%d added, %d removed since %s; folded to sequence number %d)",
        index_dir,
        version.name,
        len(snap.keep),
        len(snap.live_rows),
        len(snap.removed),
        index.version,
        snap.seq,
    )
    return version


def prune(index: Index, snap: Snapshot) -> None:
    """After the version of snap is published: the log keeps only the lines after snap.seq (the others
    are inert already: the new manifest's folded_seq), and the files of folded additions go (features;
    the stored bytes of removed ones). Safe to interrupt anywhere: a leftover file of a folded addition
    is recognised as one on the next load."""
    index.log.keep_after(snap.seq)
    folded = {int(r["id"]) for r in snap.live_rows}
    for image_id in folded:
        index.log.features_path(image_id).unlink(missing_ok=True)
    for stored_image in (index.log.dir / "images").glob("*"):  # the bytes of removed additions go too
        if stored_image.stem.isdigit() and int(stored_image.stem) in snap.removed:
            stored_image.unlink(missing_ok=True)


def _changes(index: Index, kept_rows: list[dict], snap: Snapshot) -> dict:
    """What the new version holds that no dataset has, carried on from compaction to compaction: the ids
    of the additions it keeps and the paths of the dataset images removed (so a rebuild from the dataset
    can tell what it would drop; vpr.index.build.Lineage)."""
    before = index.manifest.get("changes") or {}
    kept = {int(r["id"]) for r in kept_rows}
    added = (set(before.get("added", [])) | {int(r["id"]) for r in snap.live_rows}) & kept
    removed = set(before.get("removed_paths", []))
    gone = index.rows([index.pos_of(i) for i in snap.removed], resolve=False)
    removed |= {r["path"] for r in gone if r.get("path")}
    added_paths = {r["path"] for r in snap.live_rows if r.get("path")}
    return {"added": sorted(added), "removed_paths": sorted(removed - added_paths)}


def _publish(index: Index, index_dir: Path, snap: Snapshot) -> Path:
    """Write the kept images (positions keep) as a new version of index_dir, through the same writer as
    `vpr index`, and publish it with the last folded sequence number and the next free id."""
    keep = snap.keep
    records = index.records(keep)
    rows = index.rows([int(p) for p in keep], resolve=False)  # the index's own files stay relative
    models = Models(
        {k: (index.dir / stored(k) / "model.onnx", index.encoder_options(k)) for k in index.encoders},
        # the tie-break's features travel with their images
        index.xfeat.folder / "model.onnx" if index.xfeat is not None else None,
        index.xfeat.options if index.xfeat is not None else None,
    )
    staging = store.staging_dir(Path(index_dir))
    try:
        ivf, vectors = write_version(staging, index.conf, index.books, rows, records, models)
        section = index.backend.fold(staging, *search_vectors(rows, records, ivf, vectors))
        m = index.manifest
        keypoints = int(sum(len(r.kpts) for r in records))
        manifest = version_manifest(
            index.conf,  # upgraded: older versions' sections under their current names
            {**m["counts"], "images": len(rows), "keypoints": keypoints},
            section,
            dataset=m.get("dataset"),
            vocabulary_from=m.get("vocabulary_from"),
            learned_from=m.get("learned_from", m.get("netvlad_from")),
            skipped=m.get("skipped", []),
            compacted_from=index.version,
            calibration=m.get("calibration"),  # the null of the images it was built from
            folded_seq=snap.seq,
            next_id=snap.next_id,
            changes=_changes(index, rows, snap),
        )
        return store.publish(Path(index_dir), staging, manifest)
    except BaseException:
        store.discard(staging)
        raise
