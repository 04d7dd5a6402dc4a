"""service.state: the readers-writer lock and the shared admission of computations."""

import asyncio
import threading
import time

import pytest
from fastapi import HTTPException

from service.config import Settings
from service.state import RWLock, State


def test_a_waiting_writer_goes_before_later_readers():
    lock, order = RWLock(), []
    first = lock.read()
    first.__enter__()

    def writer():
        with lock.write():
            order.append("writer")

    def reader():
        with lock.read():
            order.append("late reader")

    w = threading.Thread(target=writer)
    w.start()
    time.sleep(0.1)  # the writer now waits for the first reader
    r = threading.Thread(target=reader)
    r.start()
    time.sleep(0.1)
    assert order == []  # the late reader does not slip in ahead of the waiting writer
    first.__exit__(None, None, None)
    w.join(2)
    r.join(2)
    assert order == ["writer", "late reader"]


def test_timed_out_work_keeps_its_slot_and_the_queue_is_bounded():
    settings = Settings(index="unused", max_concurrency=1, max_queue=1, request_timeout_s=0.2)
    state = State(settings, None, None)
    spans = []

    def slow(tag):
        def run():
            t0 = time.perf_counter()
            time.sleep(0.6)
            spans.append((tag, t0, time.perf_counter()))
            return tag

        return run

    async def scenario():
        state.slots = asyncio.Semaphore(1)
        first = asyncio.ensure_future(state.compute(slow("a"), "query"))
        await asyncio.sleep(0.05)
        second = asyncio.ensure_future(state.compute(slow("b"), "addition"))
        await asyncio.sleep(0.05)
        with pytest.raises(HTTPException) as full:  # one computing, one waiting: the third is refused
            await state.compute(slow("c"), "query")
        assert full.value.status_code == 503
        with pytest.raises(HTTPException) as late:
            await first
        assert late.value.status_code == 504 and "query exceeded the time budget" in late.value.detail
        with pytest.raises(HTTPException):
            await second  # it waited for the slot, then ran past the budget too
        await asyncio.sleep(0.8)  # let the threads finish

    asyncio.run(scenario())
    (_, _, a_end), (_, b_start, _) = sorted(spans)
    assert b_start >= a_end - 1e-3  # b started only when a's thread had ended, not when a answered 504
