"""The service folds its own live additions and removals into a new version, in the background.

`vpr serve` holds the index's writer lock, so `vpr compact` cannot run beside it; instead, after
`compact_after_changes` logged changes or `compact_after_log_bytes` of log (settings), and on an
authenticated `POST /v1/admin/compact`, a thread here:

1. takes a snapshot of the index at its last sequence number S (under the write lock: an instant);
2. writes and publishes the version of that snapshot through `vpr compact`'s own code while queries and
   writes go on (the published version's folded_seq is S: the log lines after S stay live);
3. loads the new version under the read lock (queries go on; writers wait the load), which replays
   the log lines after S;
4. under the write lock, in one critical section: the new index replays the lines logged between its
   load and now (a writer that was waiting for step 3's lock wrote them into the outgoing index), the
   service swaps to it and its retriever (the outgoing index hands any later write of a caller that
   resolved it before the swap to the new one), the log keeps only its lines after S and the folded
   additions' files go.

A new version that cannot be loaded or caught up is unpublished (CURRENT back to the served version,
its folder removed), so a compaction that keeps failing never fills the disk with versions nobody serves.

Kill -9 anywhere loses nothing acknowledged: before step 2's publish the old version and the whole log
stand; after it, the new version and the log lines after S (the earlier lines are inert, and a leftover
file of a folded addition is recognised as one).
"""

from __future__ import annotations

import gc
import threading
import time
from pathlib import Path

from vpr.errors import StorageError
from vpr.index import Index, store
from vpr.index.compact import Snapshot, fold, prune
from vpr.log import logger
from vpr.retrieval import Retriever

from . import memory


class Compactor:
    def __init__(self, state):
        self.state = state
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.last: dict | None = None  # the last compaction's outcome
        self.compactions = 0
        self._failed_at: int | None = None  # unfolded changes when the last one failed (retry after more)

    def unfolded(self) -> int:
        index = self.state.index
        return int(index.live.seq) - int(index.manifest.get("folded_seq", 0))

    def nothing_to_fold(self) -> str | None:
        """Why a compaction asked for now would do nothing (None when it would fold something)."""
        if self.unfolded() == 0:
            return "no live changes to fold"
        if len(self.state.index) == 0:
            return "every image was removed: a version must hold at least one (add images first)"
        return None

    def due(self) -> str | None:
        """Why a compaction is due now (a threshold passed), or None."""
        s, n = self.state.settings, self.unfolded()
        if self.nothing_to_fold() or (self._failed_at is not None and n < 2 * self._failed_at):
            return None
        if s.compact_after_changes and n >= s.compact_after_changes:
            return f"{n} changes since {self.state.index.version}"
        path = self.state.index.log.path
        size = path.stat().st_size if path.is_file() else 0
        if s.compact_after_log_bytes and size >= s.compact_after_log_bytes:
            return f"the log holds {size} bytes"
        return None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def maybe(self) -> None:
        """Start a compaction when one is due (after a change)."""
        reason = self.due()
        if reason is not None:
            self.start(reason)

    def start(self, reason: str) -> bool:
        """Start a background compaction; False when one is running already."""
        with self._lock:
            if self.running:
                return False
            self._thread = threading.Thread(target=self._run, args=(reason,), name="vpr-compact", daemon=True)
            self._thread.start()
            return True

    def wait(self, timeout: float | None = None) -> None:
        thread = self._thread
        if thread is not None:
            thread.join(timeout)

    def status(self) -> dict:
        s = self.state.settings
        return {
            "running": self.running,
            "unfolded_changes": self.unfolded(),
            "index_version": self.state.index.version,
            "compactions": self.compactions,
            "last": self.last,
            "compact_after_changes": s.compact_after_changes,
            "compact_after_log_bytes": s.compact_after_log_bytes,
        }

    def _run(self, reason: str) -> None:
        st = self.state
        t0 = time.monotonic()
        try:
            with st.lock.write():  # an instant: the state at one sequence number
                index = st.index
                snap = Snapshot.of(index)
            if snap.seq == int(index.manifest.get("folded_seq", 0)) or len(snap.keep) == 0:
                return
            logger.info("compacting in the background (%s)", reason)
            version = fold(index, Path(index.root), snap)  # queries and writes go on meanwhile
            new = self._swap(index, snap, version)
            self.compactions += 1
            self._failed_at = None
            self.last = {
                "version": version.name,
                "folded_seq": snap.seq,
                "images": len(snap.keep),
                "seconds": round(time.monotonic() - t0, 2),
                "reason": reason,
            }
            logger.info(
                "now serving %s (%d images, %d live changes after it), compacted in %.1f s",
                new.version,
                len(new),
                self.unfolded(),
                time.monotonic() - t0,
            )
        except Exception as exc:  # noqa: BLE001 - a failed compaction leaves the service as it was
            self._failed_at = max(1, self.unfolded())
            self.last = {
                "error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                "reason": reason,
            }
            logger.error(
                "background compaction failed (the service goes on with %s): %s", st.index.version, exc
            )

    def _swap(self, index: Index, snap: Snapshot, version: Path) -> Index:
        """Serve the published version in index's place. It is loaded under the read lock (queries go on,
        writers wait), and made the served one under the write lock after replaying the changes logged
        since its load, so that no acknowledged write is left behind in the outgoing index. A version
        that cannot be loaded is unpublished (CURRENT back to the served one, its folder removed)."""
        st = self.state
        try:
            with st.lock.read():  # writers wait for the load (it replays the log after the snapshot)
                new = Index.load(index.root, verify=False, lock=index.lock)
        except Exception:
            store.unpublish(Path(index.root), version, index.version)
            raise
        try:
            with st.lock.write():  # nothing is written from here to the swap
                caught = new.catch_up()  # the changes made between the load and now
                index.replaced_by = new  # a writer that resolved the old index before the swap writes here
                st.index, st.retriever = new, Retriever(new, time_budget_ms=st.settings.verify_budget_ms)
                try:  # served now: from here nothing is unpublished, whatever fails
                    prune(index, snap)
                except (OSError, StorageError) as exc:  # the folded lines are inert: they go next time
                    logger.warning("the folded log lines stay until the next compaction: %s", exc)
        except BaseException:
            if st.index is not new:
                new.close()
                store.unpublish(Path(index.root), version, index.version)
            raise
        if caught:
            logger.info("replayed %d change(s) logged while %s was loaded", caught, new.version)
        index.close()
        del index  # the outgoing version's arrays and search structures go back to the system now
        gc.collect()
        memory.trim()
        return new
