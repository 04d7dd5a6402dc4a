"""Queries must be held out: a query that is a database image (the same file, or the same bytes under
another name) or an image the index's model was trained on finds itself, and proves nothing."""

from __future__ import annotations

import hashlib
from pathlib import Path

from .datasets import GeoImage
from .errors import VprError
from .log import logger


def check(db_images: list[GeoImage], qims: list[GeoImage], trained_on: list[str], allow: bool) -> dict:
    """How many queries are database images (the same file, or the same bytes under another name) or
    training images; VprError unless allow (then a warning). The counts go into the report."""
    db_paths = {str(im.path.resolve()) for im in db_images}
    by_size: dict[int, list[Path]] = {}
    for im in db_images:
        if im.path.is_file():
            by_size.setdefault(im.path.stat().st_size, []).append(im.path)
    same = [q for q in qims if str(q.path.resolve()) in db_paths or _same_bytes(q.path, by_size)]
    seen = set(trained_on)
    trained = [q for q in qims if str(q.path.resolve()) in seen]
    for found, what, fix in (
        (same, "are database images of the index", "hold queries out (`vpr dataset split`)"),
        (trained, "were used to train the index's learned descriptor", "evaluate on places it never saw"),
    ):
        if found:
            msg = f"{len(found)} of {len(qims)} queries {what} (e.g. {found[0].path}): they would find themselves"
            if not allow:
                raise VprError(f"{msg}; {fix}, or pass --allow-overlap to score them anyway")
            logger.warning("%s; scored anyway (--allow-overlap)", msg)
    return {"queries_in_database": len(same), "queries_in_training": len(trained)}


def _same_bytes(path: Path, by_size: dict[int, list[Path]]) -> bool:
    """Whether a database file of the same size has the same content."""
    if not path.is_file():
        return False
    candidates = by_size.get(path.stat().st_size, [])
    if not candidates:
        return False
    digest = _sha256(path)
    return any(_sha256(c) == digest for c in candidates)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()
