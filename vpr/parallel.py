"""Process pools that are safe after OpenMP/BLAS threads have started (faiss, OpenCV, numpy).

Forking a process whose OpenMP pool is running can deadlock the child; the forkserver start method
forks workers from a clean server process instead.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor


def process_pool(workers: int, initializer=None, initargs=()) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver"),
                               initializer=initializer, initargs=initargs)
