"""vpr.index.rwlock: the index's one lock (writers go first, a thread re-enters its own hold)."""

import threading
import time

import pytest

from vpr.index.rwlock import RWLock


def _until(condition, timeout: float = 5.0) -> None:
    """Wait for a condition of the other threads (polled), failing after timeout: no fixed sleep."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.001)


def _taker(take, order: list, tag: str) -> threading.Thread:
    """A started thread that takes the lock (lock.read or lock.write) and notes tag in order inside it."""

    def run():
        with take():
            order.append(tag)

    t = threading.Thread(target=run)
    t.start()
    return t


def test_a_waiting_writer_goes_before_later_readers():
    lock, order = RWLock(), []
    first = lock.read()
    first.__enter__()

    w = _taker(lock.write, order, "writer")
    _until(lambda: lock._writers_waiting == 1)  # the writer now waits for the first reader
    r = _taker(lock.read, order, "late reader")
    _until(lambda: r.is_alive() and lock._readers == 1)  # the late reader has arrived, and waits
    assert order == []  # the late reader does not slip in ahead of the waiting writer
    first.__exit__(None, None, None)
    w.join(2)
    r.join(2)
    assert order == ["writer", "late reader"]


def test_a_reader_reads_again_while_a_writer_waits_without_deadlock():
    """A query that reads rows inside its own read (Retriever.query, then Index.get) is not stopped by a
    writer that arrived in between: it would wait for the writer, which waits for it."""
    lock, order = RWLock(), []
    inside, go_on = threading.Event(), threading.Event()

    def query():
        with lock.read():
            inside.set()
            go_on.wait(5)
            with lock.read():  # re-entered while the writer waits
                order.append("inner read")
        order.append("query done")

    q = threading.Thread(target=query)
    q.start()
    inside.wait(5)
    w = _taker(lock.write, order, "writer")
    _until(lambda: lock._writers_waiting == 1)
    go_on.set()
    q.join(5)
    w.join(5)
    assert not q.is_alive() and not w.is_alive()
    assert order == ["inner read", "query done", "writer"]


def test_a_writer_re_enters_and_keeps_others_out_until_its_outermost_release():
    lock, seen = RWLock(), []
    with lock.write():
        with lock.write(), lock.read():  # Index.add inside a write section; a read inside it
            pass
        t = threading.Thread(target=lambda: lock.read().__enter__() or seen.append("read"))
        t.start()
        time.sleep(0.05)
        assert seen == []  # still held: the inner releases did not let the reader in
    t.join(2)
    assert seen == ["read"]


def test_writing_inside_a_read_is_refused_not_a_deadlock():
    lock = RWLock()
    with lock.read(), pytest.raises(RuntimeError, match="cannot write"), lock.write():
        pass
    with lock.write():  # the refused attempt left nothing held
        pass
