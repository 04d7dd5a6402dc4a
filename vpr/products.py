"""Exact products of the stored integer descriptors (RootSIFT uint8, XFeat int8) on the CPU's 8-bit
dot-product instructions: onnxruntime's MatMulInteger (uint8 x int8 -> int32), one thread a call.

Matching a query against its candidates is such products (`vpr.verify.match_mnn_ratio`,
`vpr.features.xfeat.mutual_matches`). Their float32 products are exact as well (every partial sum is an
integer below 2^24), so both ways give the same integers and the same matches; the 8-bit one is 2-4x
cheaper (README, "Benchmarks"). Products too small to pay for a session call take float64 (exact too)."""

from __future__ import annotations

import functools

import numpy as np

# below this many entries of the product, float64 (no call overhead) is the cheaper way
SMALL = 2_048
_UINT8, _INT8, _INT32 = 2, 3, 6  # onnx.TensorProto element types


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
def matmul_integer_model() -> bytes:
    """The serialized onnx model c = MatMulInteger(a uint8 [m, k], b int8 [k, n]) int32 [m, n] (opset 13).
    Written here field by field so that serving needs no `onnx` package: it is ~110 bytes."""
    node = _field(1, "a") + _field(1, "b") + _field(2, "c") + _field(4, "MatMulInteger")
    graph = (
        _field(1, node)
        + _field(2, "products")
        + _field(11, _tensor("a", _UINT8, ("m", "k")))
        + _field(11, _tensor("b", _INT8, ("k", "n")))
        + _field(12, _tensor("c", _INT32, ("m", "n")))
    )
    return _field(1, 8) + _field(7, graph) + _field(8, _field(2, 13))  # ir_version 8, default domain 13


@functools.cache
def _session():
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # two queries' products run side by side (vpr.runtime.query_blas_threads)
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(matmul_integer_model(), opts, providers=["CPUExecutionProvider"])


def _matmul_integer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _session().run(None, {"a": np.ascontiguousarray(a), "b": np.ascontiguousarray(b)})[0]


def _small(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b.T in float64 (exact for these integers), int32: for products below SMALL entries."""
    return (a.astype(np.float64) @ b.astype(np.float64).T).astype(np.int32)


def dot_uint8(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p, shift) with p + shift[:, None] == a @ b.T exactly, for uint8 a [m, k] and b [n, k]: p int32
    [m, n], shift int32 [m]. The shift is a per-row constant (it never changes a row's order), so a
    caller that needs only its rows' order or differences adds it to what it keeps, not to all of p."""
    if a.shape[0] * b.shape[0] < SMALL:
        return _small(a, b), np.zeros(len(a), np.int32)
    signed = (np.asarray(b) ^ np.uint8(0x80)).view(np.int8)  # b - 128
    return _matmul_integer(a, signed.T), 128 * a.sum(1, dtype=np.int32)


def dot_int8(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b.T exactly, int32 [m, n], for int8 a [m, k] and b [n, k]."""
    if a.shape[0] * b.shape[0] < SMALL:
        return _small(a, b)
    shifted = (np.asarray(a) ^ np.int8(-128)).view(np.uint8)  # a + 128
    out = _matmul_integer(shifted, b.T)
    out -= 128 * b.sum(1, dtype=np.int32)[None, :]
    return out
