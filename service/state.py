"""The service's shared state: the loaded index (and its lock), its retriever, limits."""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass, field

from fastapi import HTTPException
from fastapi.concurrency import run_in_threadpool

from vpr import runtime
from vpr.index import Index
from vpr.index.rwlock import RWLock
from vpr.retrieval import Retriever

from . import memory
from .config import Settings
from .metrics import Metrics
from .sessions import Sessions

TRIM_EVERY_S = 1.0  # a server going idle trims at most this often (sequential clients go idle each time)


class LRU:
    """A small thread-safe least-recently-used map (the thumbnails made so far: ~10 KB each)."""

    def __init__(self, size: int = 2048):
        from collections import OrderedDict

        self.size, self._items, self._lock = size, OrderedDict(), threading.Lock()

    def get(self, key):
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            return None

    def put(self, key, value) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)


@dataclass
class State:
    settings: Settings
    index: Index
    retriever: Retriever
    metrics: Metrics = field(default_factory=Metrics)
    sessions: Sessions | None = None
    slots: asyncio.Semaphore | None = None
    pending: int = 0  # requests computing or waiting for a slot (touched only on the event loop)
    thumbnails: LRU = field(default_factory=LRU)
    trimmed_at: float = float("-inf")  # loop time of the last malloc trim
    compactor: object = None  # service.compaction.Compactor: folds live changes in the background

    @property
    def lock(self) -> RWLock:
        """The index's lock (vpr.index.rwlock): one for every version the service serves, passed on to
        the version a compaction loads."""
        return self.index.lock

    def queue_full(self) -> str | None:
        """Why a new request would be refused now (max_concurrency + max_queue computing or waiting for a
        slot), or None: what compute refuses with 503, and the admission of uploads from their headers."""
        if self.pending >= self.settings.max_concurrency + self.settings.max_queue:
            return f"{self.pending} requests in flight or waiting"
        return None

    async def compute(self, fn, what: str, committing: threading.Event | None = None):
        """Run fn in a worker thread under the shared limits (queries and additions alike): 503 beyond
        max_concurrency + max_queue, 504 past the request timeout, which counts the time waiting for a
        slot as well as computing. A timed-out computation keeps its slot until its thread really ends,
        so the work in flight never exceeds max_concurrency; its stages see the deadline (vpr.runtime)
        and stop at the next one. committing: set by fn when it starts a durable change (an addition),
        which is then awaited to its end and answered as it ended, never 504 once it may have committed;
        fn checks the deadline after setting it, so a change that starts too late is never made."""
        if (why := self.queue_full()) is not None:
            raise HTTPException(503, f"overloaded: {why}; retry shortly", headers={"Retry-After": "1"})
        self.pending += 1
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.settings.request_timeout_s  # the budget counts the wait too
        try:
            await asyncio.wait_for(self.slots.acquire(), self.settings.request_timeout_s)
        except TimeoutError:
            self.pending -= 1
            raise HTTPException(
                504,
                f"{what} waited {self.settings.request_timeout_s} s for a compute slot (the time budget); "
                "the server is busy, retry shortly",
                headers={"Retry-After": "5"},
            ) from None
        except BaseException:
            self.pending -= 1
            raise

        def finished(done) -> None:  # on the event loop, when the thread is really done
            if not done.cancelled():
                done.exception()  # retrieved: a request answered 504 ends quietly (vpr.runtime.OutOfTime)
            self.slots.release()
            self.pending -= 1
            now = loop.time()
            if self.pending == 0 and now - self.trimmed_at > TRIM_EVERY_S:
                self.trimmed_at = now  # idle again: what the burst decoded goes back, off the event loop
                loop.run_in_executor(None, memory.trim)

        def bounded():  # every stage inside sees what is left of the request's budget (vpr.runtime)
            with runtime.deadline(time.monotonic() + max(0.0, deadline - loop.time())):
                return fn()

        work = asyncio.ensure_future(run_in_threadpool(bounded))
        work.add_done_callback(finished)
        try:
            return await asyncio.wait_for(asyncio.shield(work), max(0.0, deadline - loop.time()))
        except TimeoutError:
            if committing is not None and committing.is_set():
                return await work  # it may have committed: answer what really happened
            raise HTTPException(
                504, f"{what} exceeded the time budget of {self.settings.request_timeout_s} s"
            ) from None
