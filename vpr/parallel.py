"""Process pools that are safe after OpenMP/BLAS threads have started (faiss, OpenCV, numpy).

Forking a process whose OpenMP pool is running can deadlock the child; the forkserver start method
forks workers from a clean server process instead.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def process_pool(workers: int, initializer=None, initargs=()) -> ProcessPoolExecutor:
    """A pool of single-threaded workers: one BLAS/OpenMP thread each, so N workers use N cores."""
    for var in THREAD_VARS:  # read by the workers' numpy/faiss at import; the parent's are loaded already
        os.environ[var] = "1"
    return ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("forkserver"),
        initializer=initializer,
        initargs=initargs,
    )
