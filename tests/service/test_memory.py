"""service.memory: the allocator settings that let memory return after a burst (glibc)."""

import platform

import pytest

from service import memory


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the arena cap and trim are glibc's")
def test_the_allocator_takes_the_arena_cap_and_trims():
    assert memory.cap_arenas(2) is True
    assert isinstance(memory.trim(), bool)
