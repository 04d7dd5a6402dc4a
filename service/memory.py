"""Memory that returns after a burst: glibc's allocator in a threaded server.

glibc gives each thread that allocates concurrently an arena of its own (up to 8 per core) and keeps
what is freed in them for reuse, so after a storm of large uploads decoded in worker threads the
resident memory stays high and climbs from one storm to the next. The service caps the arenas at the
number of compute slots (what can decode at once) and hands free memory back to the system when it
goes idle. Elsewhere (musl, macOS) both are no-ops.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_ARENA_MAX = -8  # mallopt parameter (malloc.h)


def _libc():
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


_LIBC = _libc()


def cap_arenas(n: int) -> bool:
    """At most n malloc arenas for this process (True when the allocator took it)."""
    fn = getattr(_LIBC, "mallopt", None)
    return bool(fn and fn(M_ARENA_MAX, max(1, int(n))) == 1)


def trim() -> bool:
    """Return the allocator's free memory at the top of its heaps to the system (malloc_trim)."""
    fn = getattr(_LIBC, "malloc_trim", None)
    return bool(fn and fn(0))
