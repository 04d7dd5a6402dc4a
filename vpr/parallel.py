"""Process pools that are safe after OpenMP/BLAS threads have started (faiss, OpenCV, numpy).

Forking a process whose OpenMP pool is running can deadlock the child; the forkserver start method
forks workers from a clean server process instead.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os
import sys
import threading
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from contextlib import contextmanager

from .errors import ConfigError, VprError
from .log import logger
from .registry import Registry

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _single_threaded(initializer, initargs) -> None:
    """A worker's start: one BLAS/OpenMP/OpenCV thread in it (its own environment and pools, never the
    parent's), then the pool's own initializer."""
    for var in THREAD_VARS:  # for anything the worker starts; its numpy is limited below
        os.environ[var] = "1"
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass
    if initializer is not None:
        initializer(*initargs)


class _Process(multiprocessing.context.ForkServerProcess):
    """A forkserver worker that does not run the parent's `__main__` again: vpr's jobs are functions of
    its own modules, and a script that calls vpr at its top level (no `if __name__ == "__main__":` guard)
    would otherwise run again in every worker (README, "Python")."""

    def start(self):
        main = sys.modules.get("__main__")
        hidden = {k: main.__dict__.pop(k) for k in ("__file__",) if main is not None and k in main.__dict__}
        spec = getattr(main, "__spec__", None)
        if main is not None:
            main.__spec__ = None
        try:
            super().start()
        finally:
            if main is not None:
                main.__dict__.update(hidden)
                main.__spec__ = spec


class _Context(multiprocessing.context.ForkServerContext):
    Process = _Process


def process_pool(workers: int, initializer=None, initargs=()) -> ProcessPoolExecutor:
    """A pool of single-threaded workers: one BLAS/OpenMP thread each, so N workers use N cores; the
    parent's environment and thread pools are left as they are."""
    return ProcessPoolExecutor(
        workers,
        mp_context=_Context(),
        initializer=_single_threaded,
        initargs=(initializer, initargs),
    )


_threads: ThreadPoolExecutor | None = None
_threads_lock = threading.Lock()


def threads() -> ThreadPoolExecutor:
    """The process's pool of one thread per core for the parts of one query that run side by side
    (work that releases the GIL: onnxruntime, OpenCV, numpy products); made on first use, shared by
    every query of the process (the service's included), so it never holds more threads than cores."""
    global _threads
    with _threads_lock:
        if _threads is None:
            _threads = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="vpr-query")
        return _threads


@contextmanager
def _threads_restored():
    """OpenCV's and faiss's (OpenMP) thread counts as they were before the block (a worker's init that
    ran inline, in the caller's process, sets them to one)."""
    import cv2
    import faiss

    cv, omp = cv2.getNumThreads(), faiss.omp_get_max_threads()
    try:
        yield
    finally:
        cv2.setNumThreads(cv)
        faiss.omp_set_num_threads(omp)


class LocalEngine:
    """Jobs over a pool of single-threaded processes on this machine (inline for one worker)."""

    name = "local"

    def __init__(self, workers: int | None = None, address: str | None = None):
        """address: unused (a local pool has none; the CLI refuses --address without --engine ray)."""
        self.workers = workers or os.cpu_count() or 1

    def map(self, fn, init, init_args: tuple, jobs: list):
        """fn(job) for each job, in order; init(*init_args) runs once in every worker first."""
        if self.workers <= 1:  # in this process: the thread counts the worker's init sets are put back
            with _threads_restored():
                init(*init_args)
                yield from map(fn, jobs)
            return
        with process_pool(max(1, min(self.workers, len(jobs))), init, init_args) as pool:
            yield from pool.map(fn, jobs)

    def close(self) -> None:
        pass


class _RayWorker:
    """A Ray actor: runs init once, then jobs (the actor process keeps what init prepared)."""

    def __init__(self, init, init_args):
        init(*init_args)

    def run(self, fn, job):
        return fn(job)


RAY_RETRIES = 3  # restarts of a Ray worker, and retries of the job it was running


def _init_ray(ray, kw: dict, address: str | None, tries: int = 2) -> None:
    """ray.init, once more when a local instance times out starting (its raylet is slow on a loaded
    machine: Ray raises a bare Exception then); ConfigError in one line when it cannot start or connect."""
    for attempt in range(1, tries + 1):
        try:
            ray.init(**kw, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
            return
        except Exception as exc:  # noqa: BLE001 - Ray's own start-up failures are plain Exceptions
            ray.shutdown()
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            if attempt == tries or address is not None or "timed out" not in why:
                raise ConfigError(f"cannot start or reach Ray ({address or 'local'}): {why}") from None
            logger.info("Ray's local instance timed out starting (%s); starting it once more", why)


class RayEngine:
    """Jobs as Ray actor calls over a cluster (address) or a Ray instance started on this machine.

    Every node needs this vpr installed and the dataset's image paths readable (a shared filesystem):
    jobs carry paths, not pixels. Results come back to the driver, which writes the index."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None):
        try:
            import ray
        except ImportError:
            raise ConfigError("--engine ray needs Ray: pip install 'vpr[scale]'") from None
        self.ray, self._owner = ray, False
        if address not in (None, "auto", "local"):
            _check_reachable(address)
        if not ray.is_initialized():
            kw = {"num_cpus": workers or os.cpu_count()} if address is None else {"address": address}
            _init_ray(ray, kw, address)
            self._owner = True
            logger.info(
                "Ray %s: %s",
                "cluster at " + address if address else "local instance",
                ray.cluster_resources(),
            )
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = min(workers, cpus) if workers and address is None else cpus

    def map(self, fn, init, init_args: tuple, jobs: list):
        ray = self.ray
        from ray.util import ActorPool

        # a worker process that dies (killed, out of memory) is restarted and its job retried, so a lost
        # worker costs one job's time, not the build
        retries = {"max_restarts": RAY_RETRIES, "max_task_retries": RAY_RETRIES}
        actor = ray.remote(num_cpus=1, **retries)(_RayWorker)
        args = ray.put(init_args)  # shipped once to the object store, not once per actor
        actors = [actor.remote(init, args) for _ in range(max(1, min(self.workers, len(jobs))))]
        try:
            yield from ActorPool(actors).map(lambda a, job: a.run.remote(fn, job), jobs)
        except ray.exceptions.RayError as exc:
            raise VprError(f"a Ray worker failed: {str(exc).strip().splitlines()[-1]}") from None
        finally:
            for a in actors:
                ray.kill(a)

    def close(self) -> None:
        if self._owner:
            self.ray.shutdown()


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on a Ray address nobody answers at (ray.init itself retries for minutes)."""
    import socket

    hostport = address.split("://", 1)[-1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"Ray address {address!r} is not host:port, ray://host:port or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"no Ray cluster answers at {address} ({exc.strerror or exc})") from None


def make_engine(name: str, workers: int | None = None, address: str | None = None):
    """The engine that runs indexing jobs: `local` (process pool) or `ray`."""
    return ENGINES.get(name)(workers, address)


ENGINES = Registry("engine", {"local": LocalEngine, "ray": RayEngine})
