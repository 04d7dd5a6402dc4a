"""The weights stored in an ONNX file, read from its protobuf wire format (no `onnx` package: indexing and
serving have only onnxruntime, which does not show a model's initializers).

ONNX (onnx.proto): ModelProto.graph = field 7; GraphProto.initializer = field 5 and GraphProto.node = 1
(a Constant node's tensor: NodeProto.attribute = 5, AttributeProto.t = 5); TensorProto.dims = 1,
data_type = 2, float_data = 4, name = 8, raw_data = 9, double_data = 10; data types FLOAT = 1,
FLOAT16 = 10, DOUBLE = 11. Only what the finiteness check needs is read.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

FLOAT, FLOAT16, DOUBLE = 1, 10, 11
DTYPES = {FLOAT: np.dtype("<f4"), FLOAT16: np.dtype("<f2"), DOUBLE: np.dtype("<f8")}


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def fields(buf: memoryview) -> Iterator[tuple[int, int, object]]:
    """(field number, wire type, value) of one protobuf message: an int for varints and fixed widths,
    a memoryview for length-delimited fields."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = int.from_bytes(buf[pos : pos + 8], "little"), pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            if pos + size > len(buf):
                raise ValueError("truncated field")
            value, pos = buf[pos : pos + size], pos + size
        elif wire == 5:
            value, pos = int.from_bytes(buf[pos : pos + 4], "little"), pos + 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        yield number, wire, value


def _tensor(buf: memoryview) -> tuple[str, np.ndarray | None]:
    """(name, values) of a TensorProto; values None for a type other than the floating-point ones."""
    name, dtype, raw, floats, doubles = "", FLOAT, None, [], []
    for number, wire, value in fields(buf):
        if number == 8 and wire == 2:
            name = bytes(value).decode("utf-8", "replace")
        elif number == 2 and wire == 0:
            dtype = value
        elif number == 9 and wire == 2:
            raw = bytes(value)
        elif number == 4:  # float_data: packed (wire 2) or one fixed32 each (wire 5)
            floats.append(
                np.frombuffer(bytes(value), "<f4") if wire == 2 else np.array([value], "<u4").view("<f4")
            )
        elif number == 10:
            doubles.append(
                np.frombuffer(bytes(value), "<f8") if wire == 2 else np.array([value], "<u8").view("<f8")
            )
    if dtype not in DTYPES:
        return name, None
    if raw is not None:
        return name, np.frombuffer(
            raw[: len(raw) // DTYPES[dtype].itemsize * DTYPES[dtype].itemsize], DTYPES[dtype]
        )
    parts = doubles if dtype == DOUBLE else floats
    return name, np.concatenate(parts) if parts else np.zeros(0, np.float32)


def float_tensors(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    """(name, values) of every floating-point initializer and Constant tensor of an ONNX file's graph."""
    data = memoryview(Path(path).read_bytes())
    for number, wire, graph in fields(data):
        if number != 7 or wire != 2:
            continue
        for gnum, gwire, item in fields(graph):
            if gnum == 5 and gwire == 2:
                name, values = _tensor(item)
                if values is not None:
                    yield name, values
            elif gnum == 1 and gwire == 2:  # a node: a Constant's value attribute holds a tensor
                for nnum, nwire, attr in fields(item):
                    if nnum == 5 and nwire == 2:
                        for anum, awire, t in fields(attr):
                            if anum == 5 and awire == 2:
                                name, values = _tensor(t)
                                if values is not None:
                                    yield name, values


def nonfinite(path: Path) -> list[tuple[str, int]]:
    """(tensor name, count of NaN or Inf values) of every weight of the model that is not finite."""
    return [
        (name, int((~np.isfinite(v)).sum())) for name, v in float_tensors(path) if not np.isfinite(v).all()
    ]
