"""Additions and removals on top of a published version: the one writer of an index folder at a time
(`writer_lock`) and the write-ahead log replayed in memory (`LiveSegment`); the log itself, durable
before an operation is acknowledged, is vpr.index.wal."""

from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..bovw import tfidf_vector
from ..errors import VprIndexError
from ..grow import Grow, SparseRows
from ..log import logger
from .record import ImageFeatures


@contextmanager
def writer_lock(index_dir: Path, who: str, new: bool = False):
    """Exclusive right to change INDEX/live and publish versions: one `vpr serve`, `vpr compact`, `vpr
    images add|rm` or `vpr index` at a time. new: index_dir may be a folder that is not an index yet
    (`vpr index` creating one); otherwise a folder that is not an index is refused and left untouched."""
    from .store import current_version, is_index

    index_dir = Path(index_dir)
    if (index_dir / "manifest.json").is_file():  # a version folder: its own live/ would be a second log
        raise VprIndexError(
            f"{index_dir} is a version folder of the index {index_dir.parent}; changes go through the "
            f"index folder: give {index_dir.parent}"
        )
    if not (new and not is_index(index_dir)):
        current_version(index_dir)  # not an index: say so, and create nothing there
    path = Path(index_dir) / "live" / ".writer.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            if who == "vpr compact" and holder.startswith("vpr serve"):
                raise VprIndexError(
                    f"{index_dir} is served by {holder}, which compacts its own additions in the background "
                    "(--compact-after-changes); to fold them now, ask it: POST /v1/admin/compact (with "
                    "`Authorization: Bearer <token>` when the service has one)"
                ) from None
            raise VprIndexError(f"{index_dir} is in use by {holder}; stop it first") from None
        f.seek(0)
        f.truncate()
        f.write(f"{who} (pid {os.getpid()})")
        f.flush()
        from .store import remove_stale_staging

        stale = remove_stale_staging(index_dir)
        if stale:
            logger.info("%s: removed %d staging folder(s) of an interrupted build", index_dir, len(stale))
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@dataclass
class LiveSegment:
    """Images added since the version was built and removed ids: the log replayed. What search reads of
    an addition is in memory (its global descriptors, its BoVW vector, its row); its local features
    (keypoints, descriptors, words, XFeat's) stay in its file and are read when verification asks for
    them (Index.features), so the heap does not grow by ~0.2 MB an addition."""

    kinds: tuple[str, ...] = ("vlad",)  # the global descriptor kinds every addition must carry
    vocab: int = 0  # BoVW vocabulary size (the columns of the additions' sparse vectors)
    rows: list[dict] = field(default_factory=list)
    bovw: SparseRows = None  # (unique words, unit weights) per addition, one sparse matrix
    vectors: dict[str, Grow] = field(default_factory=dict)  # kind -> [additions, d], grown in place
    removed: set[int] = field(default_factory=set)
    seq: int = 0
    keys: dict[str, int] = field(default_factory=dict)  # idempotency key -> id of the addition it made

    def __post_init__(self):
        if self.bovw is None:
            self.bovw = SparseRows(self.vocab)

    def apply(self, op: dict, feats: ImageFeatures | None, idf: np.ndarray, sqrt_tf: bool) -> None:
        """One logged operation; an addition comes with its saved features (LiveLog.load_features). Its
        cost does not grow with the index: every structure is appended to in amortised O(1)."""
        if op["op"] == "add":
            missing = [k for k in self.kinds if feats.vector(k) is None]
            if missing:
                raise VprIndexError(
                    f"added image {op['id']} has no {'/'.join(missing)} descriptor; re-add it"
                )
            self.rows.append(op["row"])
            if op["row"].get("idempotency_key") is not None:
                self.keys[op["row"]["idempotency_key"]] = int(op["id"])
            for kind in self.kinds:
                v = feats.vector(kind).astype(np.float32)
                self.vectors.setdefault(kind, Grow(v.shape, np.float32)).append(v)
            self.bovw.columns = max(self.bovw.columns, len(idf))
            self.bovw.append(*tfidf_vector(feats.words, idf, sqrt_tf))
        elif op["op"] == "remove":
            self.removed.add(int(op["id"]))
        self.seq = max(self.seq, int(op["seq"]))

    def matrix(self, kind: str, dim: int) -> np.ndarray:
        """[additions, dim] global descriptors of a kind (a view of the grown buffer, no copy)."""
        rows = self.vectors.get(kind)
        return rows.view() if rows is not None else np.zeros((0, dim), np.float32)
