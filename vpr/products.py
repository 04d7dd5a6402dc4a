"""Exact products of the stored integer descriptors (RootSIFT uint8, XFeat int8).

Matching a query against its candidates is such products (`vpr.verify.match_mnn_ratio`,
`vpr.features.xfeat.mutual_matches`), and a match is only right if the product is the exact integer.
Three kernels can compute them; which one is exact depends on the CPU, so none is trusted until it has
been checked on this machine:

- `u8s8`: onnxruntime's MatMulInteger, uint8 x int8 (the stored bytes shifted by 128). On VNNI CPUs it
  accumulates in 32 bits; on AVX2 without VNNI onnxruntime sums pairs of products in saturating 16-bit
  lanes (`vpmaddubsw`), and 68-90% of full-range products come out wrong.
- `u8u8`: MatMulInteger, uint8 x uint8: the bytes are widened to 16 bits before the pair sums, so no lane
  saturates (exact on the AVX2 and VNNI machines tried).
- `float32`: BLAS sgemm, exact for these ranges (128 x 255^2 < 2^24: every partial sum is an integer
  float32 holds exactly): right on every CPU, 1.5-2x slower than MatMulInteger on uint8.

At first use `kernel()` runs each candidate on extreme and random values at the shapes matching uses,
keeps those whose every product equals int64's, and takes the fastest of them for each dtype (logged).
`VPR_PRODUCT_KERNEL` forces one (`auto`, the default, or a name): a forced kernel that is not exact here
is refused in one line. Products too small to pay for a session call take float64 (exact too)."""

from __future__ import annotations

import functools
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

log = logging.getLogger("vpr")

# below this many entries of the product, float64 (no call overhead) is the cheaper way
SMALL = 2_048
_UINT8, _INT8, _INT32 = 2, 3, 6  # onnx.TensorProto element types
ENV = "VPR_PRODUCT_KERNEL"


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, value: int | str | bytes) -> bytes:
    """One protobuf field: an int as a varint, a str or bytes (a nested message) length-delimited."""
    if isinstance(value, int):
        return _varint(number << 3) + _varint(value)
    data = value.encode() if isinstance(value, str) else value
    return _varint(number << 3 | 2) + _varint(len(data)) + data


def _tensor(name: str, elem_type: int, dims: tuple[str, str]) -> bytes:
    """An onnx ValueInfoProto: a 2-d tensor of elem_type with named (dynamic) dimensions."""
    shape = b"".join(_field(1, _field(2, d)) for d in dims)  # TensorShapeProto.dim: Dimension.dim_param
    return _field(1, name) + _field(2, _field(1, _field(1, elem_type) + _field(2, shape)))


@functools.cache
def matmul_integer_model(b_type: int = _INT8) -> bytes:
    """The serialized onnx model c = MatMulInteger(a uint8 [m, k], b [k, n]) int32 [m, n] (opset 13), b
    int8 (the default) or uint8. Written here field by field so that serving needs no `onnx` package:
    it is ~110 bytes."""
    node = _field(1, "a") + _field(1, "b") + _field(2, "c") + _field(4, "MatMulInteger")
    graph = (
        _field(1, node)
        + _field(2, "products")
        + _field(11, _tensor("a", _UINT8, ("m", "k")))
        + _field(11, _tensor("b", b_type, ("k", "n")))
        + _field(12, _tensor("c", _INT32, ("m", "n")))
    )
    return _field(1, 8) + _field(7, graph) + _field(8, _field(2, 13))  # ir_version 8, default domain 13


@functools.cache
def _session(b_type: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # two queries' products run side by side (vpr.runtime.query_threads)
    opts.inter_op_num_threads = 1
    model = matmul_integer_model(b_type)
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def _matmul_integer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """MatMulInteger(a uint8 [m, k], b [k, n] int8 or uint8) -> int32 [m, n]."""
    b_type = _INT8 if b.dtype == np.int8 else _UINT8
    feeds = {"a": np.ascontiguousarray(a), "b": np.ascontiguousarray(b)}
    return _session(b_type).run(None, feeds)[0]


def _as_unsigned(x: np.ndarray) -> np.ndarray:
    """int8 x + 128 as uint8 (a flip of the sign bit), or uint8 x - 128 as int8 (the same flip)."""
    x = np.asarray(x)
    return (x ^ np.int8(-128)).view(np.uint8) if x.dtype == np.int8 else (x ^ np.uint8(0x80)).view(np.int8)


def _uint8_u8s8(a, b):
    return _matmul_integer(a, _as_unsigned(b).T), 128 * a.sum(1, dtype=np.int32)  # b - 128, shift back


def _int8_u8s8(a, b):
    out = _matmul_integer(_as_unsigned(a), b.T)  # (a + 128) . b
    out -= 128 * b.sum(1, dtype=np.int32)[None, :]
    return out


def _uint8_u8u8(a, b):
    return _matmul_integer(a, b.T), np.zeros(len(a), np.int32)


def _int8_u8u8(a, b):
    # (a + 128) . (b + 128) = a.b + 128 (sum a + sum b) + 128^2 k; at most 64 x 255^2 in int32
    out = _matmul_integer(_as_unsigned(a), _as_unsigned(b).T)
    out -= 128 * (a.sum(1, dtype=np.int32)[:, None] + b.sum(1, dtype=np.int32)[None, :])
    out -= np.int32(128 * 128 * a.shape[1])
    return out


def _float32(a, b):
    return (np.asarray(a, np.float32) @ np.asarray(b, np.float32).T).astype(np.int32)


def _uint8_float32(a, b):
    return _float32(a, b), np.zeros(len(a), np.int32)


@dataclass(frozen=True)
class Kernel:
    """One way to compute the products: `uint8(a, b)` -> (p, shift) with p + shift[:, None] == a @ b.T,
    `int8(a, b)` -> a @ b.T, both int32."""

    name: str
    describe: str
    uint8: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    int8: Callable[[np.ndarray, np.ndarray], np.ndarray]


KERNELS = {
    k.name: k
    for k in (
        Kernel("u8s8", "onnxruntime MatMulInteger uint8 x int8", _uint8_u8s8, _int8_u8s8),
        Kernel("u8u8", "onnxruntime MatMulInteger uint8 x uint8", _uint8_u8u8, _int8_u8u8),
        Kernel("float32", "float32 BLAS (sgemm)", _uint8_float32, _float32),
    )
}


DTYPES = ("uint8", "int8")


def _check_cases(seed: int = 0):
    """(dtype name, a, b) cases at the shapes matching takes (one row, a shortlist's rows, a RootSIFT pair,
    an XFeat pair), each holding the extreme rows (every byte at its largest or smallest) beside random
    ones: a kernel that saturates or truncates anywhere in these ranges fails on them."""
    rng = np.random.default_rng(seed)
    for m, n in ((1, 300), (3, 700), (60, 65), (700, 650), (1024, 1024)):
        a = rng.integers(0, 256, (m, 128)).astype(np.uint8)
        b = rng.integers(0, 256, (n, 128)).astype(np.uint8)
        a[0], b[0], b[1] = 255, 255, 0
        if m > 1:
            a[1] = 0
        yield "uint8", a, b
        x = rng.integers(-128, 128, (m, 64)).astype(np.int8)
        y = rng.integers(-128, 128, (n, 64)).astype(np.int8)
        x[0], y[0], y[1] = -128, -128, 127
        if m > 1:
            x[1] = 127
        yield "int8", x, y


def _run(k: Kernel, dtype: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """k's a @ b.T for dtype's entry point, int64."""
    if dtype == "int8":
        return k.int8(a, b).astype(np.int64)
    p, shift = k.uint8(a, b)
    return p.astype(np.int64) + shift.astype(np.int64)[:, None]


def mismatch(k: Kernel, dtypes: tuple[str, ...] = DTYPES) -> str | None:
    """None when every product of k on the check cases (of dtypes) equals int64's, else what differed
    first."""
    for dtype, a, b in _check_cases():
        if dtype not in dtypes:
            continue
        want = (a.astype(np.float64) @ b.astype(np.float64).T).astype(np.int64)  # exact below 2^53
        try:
            got = _run(k, dtype, a, b)
        except Exception as exc:  # noqa: BLE001 - a kernel that cannot run here is not exact here
            return f"{type(exc).__name__}: {exc}"
        if got.shape != want.shape:
            return f"{dtype} {a.shape} x {b.shape}: shape {got.shape}"
        bad = got != want
        if bad.any():
            i, j = np.argwhere(bad)[0]
            return (
                f"{dtype} {a.shape[0]}x{a.shape[1]} by {b.shape[0]}: {int(bad.sum())} of "
                f"{bad.size} products wrong (e.g. [{i}, {j}] {got[i, j]} != {want[i, j]})"
            )
    return None


def _speed_ms(k: Kernel, dtype: str, reps: int = 5) -> float:
    """k's best ms of reps on a typical pair (RootSIFT 700 x 700 x 128, XFeat 1,024 x 1,024 x 64)."""
    rng = np.random.default_rng(1)
    shape = (700, 128) if dtype == "uint8" else (1024, 64)
    lo, hi = (0, 256) if dtype == "uint8" else (-128, 128)
    a, b = (rng.integers(lo, hi, shape).astype(dtype) for _ in range(2))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        _run(k, dtype, a, b)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


_lock = threading.Lock()
_chosen: dict[str, Kernel] = {}


def choose(forced: str | None = None) -> dict[str, Kernel]:
    """The kernel for each dtype here: `forced` (or VPR_PRODUCT_KERNEL) for both when set and not `auto`,
    refused when it is not exact on this CPU; else the fastest of the kernels that are exact (they give
    the same integers, so which one wins changes no answer)."""
    name = (forced or os.environ.get(ENV) or "auto").strip()
    if name != "auto":
        if name not in KERNELS:
            raise ConfigError(f"{ENV}={name!r} is unknown; valid: {{auto,{','.join(KERNELS)}}}")
        why = mismatch(KERNELS[name])
        if why:
            raise ConfigError(f"{ENV}={name}: {KERNELS[name].describe} is not exact on this CPU ({why})")
        return dict.fromkeys(DTYPES, KERNELS[name])
    out = {}
    for dtype in DTYPES:
        exact = []
        for k in KERNELS.values():
            why = mismatch(k, (dtype,))
            if why is None:
                exact.append(k)
            else:
                log.info("products: %s is not exact on this CPU (%s); not used", k.describe, why)
        if not exact:  # pragma: no cover - float32 is exact wherever IEEE arithmetic is
            raise ConfigError(f"no exact {dtype} product kernel on this CPU, float32 BLAS included")
        out[dtype] = min(exact, key=lambda k: _speed_ms(k, dtype))
    return out


def kernel(dtype: str = "uint8") -> Kernel:
    """The process's product kernel for dtype (`uint8` RootSIFT, `int8` XFeat), chosen at first use
    (logged) and kept."""
    if not _chosen:
        with _lock:
            if not _chosen:
                picked = choose()
                for name, k in picked.items():
                    log.info(
                        "products: %s descriptors on %s (%s), exact on this CPU", name, k.name, k.describe
                    )
                _chosen.update(picked)
    return _chosen[dtype]


def use(name: str | None) -> dict[str, Kernel]:
    """Set the process's kernels (a name, checked as `choose` does; None: choose again at next use)."""
    with _lock:
        _chosen.clear()
        if name:
            _chosen.update(choose(name))
    return dict(_chosen)


def _small(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b.T in float64 (exact for these integers), int32: for products below SMALL entries."""
    return (a.astype(np.float64) @ b.astype(np.float64).T).astype(np.int32)


def dot_uint8(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p, shift) with p + shift[:, None] == a @ b.T exactly, for uint8 a [m, k] and b [n, k]: p int32
    [m, n], shift int32 [m]. The shift is a per-row constant (it never changes a row's order), so a
    caller that needs only its rows' order or differences adds it to what it keeps, not to all of p."""
    if a.shape[0] * b.shape[0] < SMALL:
        return _small(a, b), np.zeros(len(a), np.int32)
    return kernel("uint8").uint8(np.asarray(a), np.asarray(b))


def dot_int8(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b.T exactly, int32 [m, n], for int8 a [m, k] and b [n, k]."""
    if a.shape[0] * b.shape[0] < SMALL:
        return _small(a, b)
    return kernel("int8").int8(np.asarray(a), np.asarray(b))
