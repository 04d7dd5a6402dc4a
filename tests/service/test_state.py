"""service.state: the shared admission of computations (the lock is the index's: tests/index/test_rwlock.py)."""

import asyncio
import time

import pytest
from fastapi import HTTPException

from service.config import Settings
from service.state import State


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
        t0 = time.perf_counter()
        with pytest.raises(HTTPException) as waited:
            await second  # the budget counts the wait: a's thread still holds the only slot
        assert waited.value.status_code == 504 and "waited 0.2 s for a compute slot" in waited.value.detail
        assert time.perf_counter() - t0 < 0.3  # answered at its budget, not after a's thread ended
        await asyncio.sleep(0.8)  # let the threads finish

    asyncio.run(scenario())
    # a's thread kept the slot past its 504, so b, which never got it within its budget, never ran
    assert [tag for tag, _, _ in spans] == ["a"] and state.pending == 0
