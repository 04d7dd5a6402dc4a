"""`vpr compact`: fold live additions and removals into a new version (no feature re-extraction)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..errors import VprError
from ..log import logger
from . import store
from .build import search_vectors, write_arrays, write_global
from .live import writer_lock
from .loaded import Index


def main(index_dir: Path) -> Path:
    """Publish a version holding the live images of index_dir (ids kept), then empty its log."""
    with writer_lock(Path(index_dir), "vpr compact"):
        return _compact(Path(index_dir))


def _compact(index_dir: Path) -> Path:
    index = Index.load(index_dir)
    keep = np.nonzero(index.alive)[0]
    if len(keep) == 0:
        raise VprError(f"{index_dir}: every image was removed; nothing to compact")
    folded = index.live.seq
    if folded == int(index.manifest.get("folded_seq", 0)):
        logger.info("%s: no additions or removals to fold", index_dir)
        return index.dir
    feats = [index.features(int(p)) for p in keep]
    vectors = {
        kind: np.concatenate([np.asarray(g.vectors), g.live_matrix()])[keep]
        for kind, g in index.globals.items()
    }
    rows = index.rows([int(p) for p in keep])
    has_desc = all(d is not None for _, _, d in feats)
    staging = store.staging_dir(Path(index_dir))
    try:
        words = [np.asarray(w) for _, w, _ in feats]
        ivf = write_arrays(
            staging,
            index.conf,
            index.books,
            rows,
            [np.asarray(k) for k, _, _ in feats],
            [np.asarray(d) for _, _, d in feats] if has_desc else None,
            words,
            vectors["vlad"],
        )
        if "netvlad" in vectors:
            colour = index.netvlad_colour
            encoder = None if colour is None else {"colour": colour}
            write_global(
                staging, "netvlad", vectors["netvlad"], index.dir / "netvlad" / "model.onnx", encoder
            )
        ids, positions, bovw = search_vectors(rows, words, ivf)
        section = index.backend.fold(staging, ids, positions, vectors, bovw)
        m = index.manifest
        counts = {**m["counts"], "images": len(rows), "keypoints": int(sum(len(k) for k, _, _ in feats))}
        version = store.publish(
            Path(index_dir),
            staging,
            {
                "config": m["config"],
                "dataset": m.get("dataset"),
                "vocabulary_from": m.get("vocabulary_from"),
                "netvlad_from": m.get("netvlad_from"),
                "counts": counts,
                "skipped": m.get("skipped", []),
                "compacted_from": index.version,
                "folded_seq": folded,
                "next_id": index.next_id(),
                "backend": section,
            },
        )
    except BaseException:
        store.discard(staging)
        raise
    # the new manifest's folded_seq already makes the old log lines inert; now drop them
    index.log.reset()
    shutil.rmtree(index.log.dir / "feats", ignore_errors=True)
    logger.info(
        "compacted %s into %s: %d images (%d added, %d removed since %s)",
        index_dir,
        version.name,
        len(rows),
        len(index.live.rows),
        len(index.live.removed),
        index.version,
    )
    return version
