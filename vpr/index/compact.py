"""`vpr compact`: fold live additions and removals into a new version (no feature re-extraction)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..errors import VprError
from ..log import logger
from ..search import stored
from . import store
from .live import writer_lock
from .loaded import Index
from .write import Models, search_vectors, version_manifest, write_version


def main(index_dir: Path) -> Path:
    """Publish a version holding the live images of index_dir (ids kept), then empty its log."""
    with writer_lock(Path(index_dir), "vpr compact"):
        return _compact(Path(index_dir))


def _compact(index_dir: Path) -> Path:
    index = Index.load(index_dir)
    keep = np.nonzero(index.alive)[0]
    if len(keep) == 0:
        raise VprError(f"{index_dir}: every image was removed; nothing to compact")
    if index.live.seq == int(index.manifest.get("folded_seq", 0)):
        logger.info("%s: no additions or removals to fold", index_dir)
        return index.dir
    version = _publish(index, index_dir, keep)
    # the new manifest's folded_seq already makes the old log lines inert; now drop them
    index.log.reset()
    shutil.rmtree(index.log.dir / "feats", ignore_errors=True)
    for stored_image in (index.log.dir / "images").glob("*"):  # the bytes of removed additions go too
        if stored_image.stem.isdigit() and int(stored_image.stem) in index.live.removed:
            stored_image.unlink(missing_ok=True)
    logger.info(
        "compacted %s into %s: %d images (%d added, %d removed since %s)",
        index_dir,
        version.name,
        len(keep),
        index.num_added,
        len(index.live.removed),
        index.version,
    )
    return version


def _changes(index: Index, kept_rows: list[dict]) -> dict:
    """What the new version holds that no dataset has, carried on from compaction to compaction: the ids
    of the additions it keeps and the paths of the dataset images removed (so a rebuild from the dataset
    can tell what it would drop; vpr.index.build.Lineage)."""
    before = index.manifest.get("changes") or {}
    kept = {int(r["id"]) for r in kept_rows}
    added = (set(before.get("added", [])) | {int(r["id"]) for r in index.live.rows}) & kept
    removed = set(before.get("removed_paths", []))
    removed |= {r["path"] for r in index.rows([index.pos_of(i) for i in index.live.removed]) if r.get("path")}
    added_paths = {r["path"] for r in index.live.rows if r.get("path")}
    return {"added": sorted(added), "removed_paths": sorted(removed - added_paths)}


def _publish(index: Index, index_dir: Path, keep: np.ndarray) -> Path:
    """Write the kept images (positions keep) as a new version of index_dir, through the same writer as
    `vpr index`, and publish it with the last folded sequence number and the next free id."""
    records = index.records(keep)
    rows = index.rows([int(p) for p in keep])
    learned = index.dir / stored("learned")
    colour = index.learned_colour
    models = Models(
        learned / "model.onnx" if "learned" in index.kinds else None,
        None if colour is None else {"colour": colour},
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
            folded_seq=index.live.seq,
            next_id=index.next_id(),
            changes=_changes(index, rows),
        )
        return store.publish(Path(index_dir), staging, manifest)
    except BaseException:
        store.discard(staging)
        raise
