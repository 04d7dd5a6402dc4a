"""The one lock of a loaded index: many readers (queries) or one writer (an addition, a removal, a
compaction's snapshot and swap), never a writer changing arrays a reader is using.

The index owns it (`Index.lock`) and passes it on to the version that replaces it after a compaction,
so every caller (the service, the Python API, the retriever) holds the same lock whatever version it
reads. A waiting writer goes before readers that arrive after it, so a stream of queries cannot starve
it. A thread may take the lock again inside itself (a write section that calls `Index.add`, a query
that reads rows), but never ask to write while it reads: that would wait for itself, and is refused.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager


class RWLock:
    """Readers-writer lock, writer-preferring, re-entrant within a thread."""

    def __init__(self):
        self._cond = threading.Condition()
        self._readers = 0  # threads holding it to read (each counted once)
        self._writer: int | None = None  # the thread holding it to write
        self._writers_waiting = 0
        self._held = threading.local()  # this thread's depth: reads, writes

    def _depth(self) -> tuple[int, int]:
        return getattr(self._held, "reads", 0), getattr(self._held, "writes", 0)

    @contextmanager
    def _again(self, which: str):
        """A hold this thread already has, taken once more (counted, released with it)."""
        setattr(self._held, which, getattr(self._held, which) + 1)
        try:
            yield
        finally:
            setattr(self._held, which, getattr(self._held, which) - 1)

    @contextmanager
    def read(self):
        reads, writes = self._depth()
        if reads or writes:  # re-entered: this thread already keeps writers out
            with self._again("writes" if writes else "reads"):
                yield
            return
        with self._cond:
            while self._writer is not None or self._writers_waiting:
                self._cond.wait()
            self._readers += 1
        self._held.reads = 1
        try:
            yield
        finally:
            self._held.reads = 0
            with self._cond:
                self._readers -= 1
                self._cond.notify_all()

    @contextmanager
    def write(self):
        reads, writes = self._depth()
        if writes:
            with self._again("writes"):
                yield
            return
        if reads:
            raise RuntimeError("a thread reading the index cannot write to it inside that read")
        me = threading.get_ident()
        with self._cond:
            self._writers_waiting += 1
            while self._writer is not None or self._readers:
                self._cond.wait()
            self._writers_waiting -= 1
            self._writer = me
        self._held.writes = 1
        try:
            yield
        finally:
            self._held.writes = 0
            with self._cond:
                self._writer = None
                self._cond.notify_all()
