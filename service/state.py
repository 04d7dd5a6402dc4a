"""The service's shared state: the loaded index, its retriever, a readers-writer lock, limits."""

from __future__ import annotations

import asyncio
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field

from vpr.index import Index
from vpr.retrieval import Retriever

from .config import Settings
from .metrics import Metrics


class RWLock:
    """Many concurrent queries, or one add/remove: a writer never changes arrays a reader is using."""

    def __init__(self):
        self._cond = threading.Condition()
        self._readers = 0
        self._writer = False

    @contextmanager
    def read(self):
        with self._cond:
            while self._writer:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                self._cond.notify_all()

    @contextmanager
    def write(self):
        with self._cond:
            while self._writer or self._readers:
                self._cond.wait()
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._cond.notify_all()


@dataclass
class State:
    settings: Settings
    index: Index
    retriever: Retriever
    lock: RWLock = field(default_factory=RWLock)
    metrics: Metrics = field(default_factory=Metrics)
    slots: asyncio.Semaphore | None = None
    pending: int = 0  # queries running or waiting (touched only on the event loop)
