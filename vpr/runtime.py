"""onnxruntime sessions of the models vpr runs (the learned descriptor, XFeat): CPU, threads as asked,
a one-line error for a missing or broken file. Serving needs only this, never torch."""

from __future__ import annotations

import functools
import os
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from .errors import ConfigError, VprError

_local = threading.local()


class OutOfTime(VprError):
    """The calling request's deadline passed (vpr.runtime.deadline): its work stops at the next stage."""


@contextmanager
def deadline(at: float | None):
    """Work on this thread inside the block must end by time.monotonic() == at (None: no deadline): each
    stage's own budget is capped by what is left (remaining_ms), and check_deadline ends it when none is.
    The service sets one per request, so a request answered 504 gives its compute slot back promptly."""
    before = getattr(_local, "deadline", None)
    _local.deadline = at
    try:
        yield
    finally:
        _local.deadline = before


def remaining_ms() -> float:
    """Milliseconds left before this thread's deadline (inf without one)."""
    at = getattr(_local, "deadline", None)
    return float("inf") if at is None else (at - time.monotonic()) * 1e3


def check_deadline(stage: str) -> None:
    """OutOfTime when this thread's deadline has passed (before `stage`)."""
    if remaining_ms() <= 0:
        raise OutOfTime(f"out of the request's time budget before {stage}")


def onnx_session(path: Path, threads: int | None, missing: str):
    """An onnxruntime CPU session of the model at path (threads intra-op threads when given); ConfigError
    `path: missing` when there is no file, naming the problem when it is not a loadable model."""
    import onnxruntime as ort

    if not path.is_file():
        raise ConfigError(f"{path}: {missing}")
    opts = ort.SessionOptions()
    # no busy-waiting between runs: a spinning pool takes the cores that matching and RANSAC need next
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types for bad files
        raise ConfigError(f"{path}: not a loadable ONNX model ({exc})") from None


@functools.cache
def _query_blas() -> tuple[int, list]:
    """(the BLAS thread count of a query, the libraries it applies to: numpy's and OpenCV's, not faiss's);
    (0, []) when VPR_QUERY_BLAS_THREADS is 0 (leave the libraries' own)."""
    given = os.environ.get("VPR_QUERY_BLAS_THREADS", "1")
    try:
        n = int(given)
    except ValueError:
        raise ConfigError(
            f"VPR_QUERY_BLAS_THREADS must be an integer (0: the libraries' own), got {given!r}"
        ) from None
    if n <= 0:
        return 0, []
    from threadpoolctl import ThreadpoolController

    libs = ThreadpoolController().select(user_api="blas").lib_controllers
    return n, [lib for lib in libs if "faiss" not in Path(lib.filepath).parent.name]


_scope_lock = threading.Lock()
_scope: dict = {"depth": 0, "saved": []}


@contextmanager
def query_threads():
    """numpy's and OpenCV's BLAS at one thread each while any query of this process runs, the host's own
    counts back when the last one ends (a library leaves its host alone). A query's products are small
    (XFeat matching: 1,024 x 64 by 64 x 1,024; RootSIFT: ~2,000 x 128) and two of them run at once
    (vpr.parallel.threads, or two requests of the service): a second BLAS thread each oversubscribes the
    cores (one XFeat match took 4-10 ms with two threads, 3.4-4.5 ms with one, on 2 cores). faiss's own
    BLAS keeps its threads; VPR_QUERY_BLAS_THREADS sets another count (0: leave the libraries' own)."""
    n, libs = _query_blas()
    if not libs:
        yield
        return
    with _scope_lock:
        if _scope["depth"] == 0:
            _scope["saved"] = [lib.num_threads for lib in libs]
            for lib in libs:
                lib.set_num_threads(n)
        _scope["depth"] += 1
    try:
        yield
    finally:
        with _scope_lock:
            _scope["depth"] -= 1
            if _scope["depth"] == 0:
                for lib, k in zip(libs, _scope["saved"]):
                    lib.set_num_threads(k)


def query_scope(fn):
    """fn run inside query_threads (a Retriever's entry points)."""

    @functools.wraps(fn)
    def run(*args, **kw):
        with query_threads():
            return fn(*args, **kw)

    return run
