"""Durable changes to a loaded index: what is written, in which order, and the ids handed out.

An addition's uploaded bytes and features are written and fsync'd first, then its log line; only then
is it applied in memory and acknowledged (vpr.index.wal has the log's guarantees). A removal is one
log line. The writer never applies anything itself: it returns the logged operation, which the index
applies under its lock (`Index._apply`).
"""

from __future__ import annotations

from ..errors import StorageError, VprIndexError
from ..log import logger
from .idmap import IdMap
from .live import LiveSegment
from .record import ImageFeatures
from .store import MAX_ID
from .wal import LiveLog


class Writer:
    """The log's writing side for one loaded version (its manifest) and its live state."""

    def __init__(self, log: LiveLog, manifest: dict, ids: IdMap, live: LiveSegment):
        self.log, self.manifest, self.ids, self.live = log, manifest, ids, live
        self.id_floor = 0  # ids below this were handed out by an earlier writer (the mark, stray files)

    def next_id(self) -> int:
        """A fresh id: never one handed out before, even if that image was removed and compacted away, or
        its log line lost (the log's mark), or its files written but never acknowledged."""
        return max(self.ids.top_id() + 1, int(self.manifest.get("next_id", 0)), self.id_floor)

    def check_strays(self) -> None:
        """Raise the id floor to the log's mark and past the feature files no log line refers to, which
        are reported (an addition written but not acknowledged: a crash before its log line) and never
        overwritten."""
        mark = self.log.mark()
        logged = {int(r["id"]) for r in self.live.rows}
        # a file of an id below the version's next id is a compaction's leftover (one interrupted before
        # its prune ended: the addition was folded, or removed and folded away), not a stray
        folded = int(self.manifest.get("next_id", 0)) if self.manifest.get("compacted_from") else 0
        strays = [i for i in self.log.orphans(logged) if i >= folded]
        if strays:
            why = (
                "additions that were never acknowledged (a crash before their log line)"
                if mark is not None
                else "additions never acknowledged, or acknowledged ones whose log lines are gone (without "
                "the log's mark, which cannot be told)"
            )
            logger.warning(
                "%s: %d feature file(s) with no log line (e.g. feats/%d.npz): %s; left in place, their ids "
                "not reused",
                self.log.dir,
                len(strays),
                strays[0],
                why,
            )
        self.id_floor = max([mark["next_id"] if mark else 0, *(i + 1 for i in strays)])

    def add(
        self, row: dict, features: ImageFeatures, kinds: list[str], image_bytes: bytes | None, ext: str
    ) -> dict:
        """Write an addition durably (its bytes and features, then its log line); the logged operation.
        features must carry every kind the index holds: refused before anything is written."""
        missing = [k for k in kinds if features.vector(k) is None]
        if missing:
            raise VprIndexError(f"this index holds {'/'.join(missing)} descriptors: an addition needs them")
        image_id = self.next_id()
        if image_id > MAX_ID:
            raise VprIndexError(f"{self.log.dir}: every image id up to {MAX_ID} has been handed out")
        row = {**row, "id": image_id}
        written = []
        try:
            if image_bytes is not None:
                path = self.log.image_path(image_id, ext)
                written.append(path)
                self.log.save_image(path, image_bytes)
                row["path"] = path.relative_to(self.log.dir.parent).as_posix()  # the index folder may move
            written.append(self.log.features_path(image_id))
            self.log.save_features(image_id, features)
            op = {"seq": self.live.seq + 1, "op": "add", "id": image_id, "row": row}
            self.log.append(op)
        except StorageError:
            if self.log.failed is None:  # never acknowledged and not in the log: nothing of it stays behind
                for p in written:
                    p.unlink(missing_ok=True)
            raise
        return op

    def remove(self, image_id: int) -> dict | None:
        """Log a removal; the logged operation, or None when there is no such live image."""
        if self.ids.pos_of(image_id) is None or image_id in self.live.removed:
            return None
        op = {"seq": self.live.seq + 1, "op": "remove", "id": int(image_id)}
        self.log.append(op)
        return op
