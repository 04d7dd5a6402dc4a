"""The exact 8-bit products of stored descriptors (vpr.products) and the matchers built on them."""

import numpy as np
import pytest

from vpr import products
from vpr.features.xfeat import mutual_matches
from vpr.verify import match_mnn_ratio


@pytest.mark.parametrize("rows", [3, 60, 700])  # below and above products.SMALL
def test_products_equal_the_int64_product_at_the_extreme_values(rows):
    rng = np.random.default_rng(rows)
    a = rng.integers(0, 256, (rows, 128)).astype(np.uint8)
    b = rng.integers(0, 256, (rows + 5, 128)).astype(np.uint8)
    a[0], b[0] = 255, 255  # the largest product a row can have
    p, shift = products.dot_uint8(a, b)
    assert p.dtype == np.int32
    assert np.array_equal(p.astype(np.int64) + shift[:, None], a.astype(np.int64) @ b.astype(np.int64).T)
    x = rng.integers(-128, 128, (rows, 64)).astype(np.int8)
    y = rng.integers(-128, 128, (rows + 5, 64)).astype(np.int8)
    x[0], y[0], y[1] = -128, -128, 127
    assert np.array_equal(products.dot_int8(x, y), x.astype(np.int64) @ y.astype(np.int64).T)
    assert (rows * (rows + 5) >= products.SMALL) == (shift.any())  # the 8-bit path shifts, float64 not


def test_the_product_model_is_a_valid_onnx_model():
    onnx = pytest.importorskip("onnx")
    model = onnx.load_from_string(products.matmul_integer_model())
    onnx.checker.check_model(model, full_check=True)
    assert [n.op_type for n in model.graph.node] == ["MatMulInteger"]
    assert [i.type.tensor_type.elem_type for i in model.graph.input] == [
        onnx.TensorProto.UINT8,
        onnx.TensorProto.INT8,
    ]
    assert model.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.INT32


def test_matches_of_stored_descriptors_are_those_of_their_float_products():
    """uint8 RootSIFT and int8 XFeat take the 8-bit products; the same values as float32 must give the
    same matches, equal distances (duplicated rows) included."""
    rng = np.random.default_rng(7)
    d0 = rng.integers(0, 60, (400, 128)).astype(np.uint8)
    d1 = np.concatenate([d0[:100], d0[:100], rng.integers(0, 60, (300, 128))]).astype(np.uint8)
    d1[100:150] = np.clip(d1[100:150].astype(int) + rng.integers(-2, 3, (50, 128)), 0, 255)
    got = match_mnn_ratio(d0, d1)
    assert np.array_equal(got, match_mnn_ratio(d0.astype(np.float32), d1.astype(np.float32)))
    # rows 0-99 of d0 are in d1 twice (50-99 exactly twice): each matches its first copy, never the second
    assert {tuple(m) for m in got.tolist()} == {(i, i) for i in range(100)}
    x = rng.integers(-40, 40, (500, 64)).astype(np.int8)
    y = np.concatenate([x[:200], rng.integers(-40, 40, (400, 64))]).astype(np.int8)
    want = (x.astype(np.float32) @ y.astype(np.float32).T).argmax(1)
    back = (y.astype(np.float32) @ x.astype(np.float32).T).argmax(1)
    expected = [(i, int(j)) for i, j in enumerate(want) if back[j] == i]
    assert [tuple(m) for m in mutual_matches(x, y).tolist()] == expected and len(expected) >= 250
