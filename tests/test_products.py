"""The exact products of stored descriptors (vpr.products): every kernel against int64, the choice of
kernel on this CPU, and the matchers built on them."""

import numpy as np
import pytest

from vpr import products
from vpr.errors import ConfigError
from vpr.features.xfeat import mutual_matches
from vpr.verify import match_mnn_ratio

EXACT_HERE = {name: products.mismatch(k) is None for name, k in products.KERNELS.items()}


@pytest.fixture
def forced(request, monkeypatch):
    """The process's kernel forced to request.param for one test (skipped where it is not exact here:
    then choosing it must be refused, which test_a_kernel_that_is_not_exact_here_is_refused checks)."""
    name = request.param
    if not EXACT_HERE[name]:
        pytest.skip(
            f"{products.KERNELS[name].describe} is not exact on this CPU: {products.mismatch(products.KERNELS[name])}"
        )
    monkeypatch.setattr(products, "_chosen", products.choose(name))
    yield name


def _extremes(rows: int, rng):
    a = rng.integers(0, 256, (rows, 128)).astype(np.uint8)
    b = rng.integers(0, 256, (rows + 5, 128)).astype(np.uint8)
    a[0], b[0], b[1] = 255, 255, 0  # the largest product a row can have, and the smallest
    x = rng.integers(-128, 128, (rows, 64)).astype(np.int8)
    y = rng.integers(-128, 128, (rows + 5, 64)).astype(np.int8)
    x[0], y[0], y[1] = -128, -128, 127
    return a, b, x, y


@pytest.mark.parametrize("forced", list(products.KERNELS), indirect=True)
@pytest.mark.parametrize("rows", [3, 60, 700])  # below and above products.SMALL
def test_every_kernel_equals_the_int64_product_at_the_extreme_values(forced, rows):
    a, b, x, y = _extremes(rows, np.random.default_rng(rows))
    p, shift = products.dot_uint8(a, b)
    assert p.dtype == np.int32 and products.kernel("uint8").name == products.kernel("int8").name == forced
    assert np.array_equal(p.astype(np.int64) + shift[:, None], a.astype(np.int64) @ b.astype(np.int64).T)
    assert np.array_equal(products.dot_int8(x, y), x.astype(np.int64) @ y.astype(np.int64).T)


@pytest.mark.parametrize("forced", list(products.KERNELS), indirect=True)
def test_every_kernel_equals_int64_on_random_full_range_products(forced):
    rng = np.random.default_rng(11)
    for m, n in ((1, 4000), (900, 1100)):
        a, b = rng.integers(0, 256, (m, 128), dtype=np.uint8), rng.integers(0, 256, (n, 128), dtype=np.uint8)
        p, shift = products.dot_uint8(a, b)
        assert np.array_equal(p.astype(np.int64) + shift[:, None], a.astype(np.int64) @ b.astype(np.int64).T)
        x, y = (
            rng.integers(-128, 128, (m, 64), dtype=np.int8),
            rng.integers(-128, 128, (n, 64), dtype=np.int8),
        )
        assert np.array_equal(products.dot_int8(x, y), x.astype(np.int64) @ y.astype(np.int64).T)


def test_the_chosen_kernels_are_exact_here(monkeypatch):
    monkeypatch.delenv(products.ENV, raising=False)
    chosen = products.choose()
    assert set(chosen) == {"uint8", "int8"}
    assert all(EXACT_HERE[k.name] for k in chosen.values())
    assert EXACT_HERE["float32"]  # the reference is exact on every CPU


def test_a_kernel_that_is_not_exact_here_is_refused(monkeypatch):
    """A kernel that saturates (as onnxruntime's uint8 x int8 does on AVX2 without VNNI) is never chosen,
    and forcing it fails in one line; modelled here by a kernel that saturates its pair sums at 16 bits."""

    def saturating(a, b):
        prods = a.astype(np.int64)[:, None, :] * b.astype(np.int64)[None, :, :]
        pairs = np.clip(prods[..., 0::2] + prods[..., 1::2], -32768, 32767)
        return pairs.sum(-1).astype(np.int32)

    bad = products.Kernel(
        "bad", "a saturating kernel", lambda a, b: (saturating(a, b), np.zeros(len(a), np.int32)), saturating
    )
    kernels = {"bad": bad, **products.KERNELS}
    monkeypatch.setattr(products, "KERNELS", kernels)
    monkeypatch.setattr(products, "_check_cases", _small_cases)
    assert "products wrong" in products.mismatch(bad)
    assert "bad" not in {k.name for k in products.choose("auto").values()}
    with pytest.raises(
        ConfigError,
        match=r"^VPR_PRODUCT_KERNEL=bad: a saturating kernel is not exact on this CPU \(uint8 6x128",
    ):
        products.choose("bad")
    monkeypatch.setenv(products.ENV, "bad")
    with pytest.raises(ConfigError, match="not exact on this CPU"):
        products.choose()
    monkeypatch.setenv(products.ENV, "nope")
    with pytest.raises(ConfigError, match=r"unknown; valid: \{auto,bad,u8s8,u8u8,float32\}"):
        products.choose()


def _small_cases(seed: int = 0):
    """The check's cases at small shapes (the saturating model is a slow numpy broadcast)."""
    rng = np.random.default_rng(0)
    a, b, x, y = _extremes(6, rng)
    return [("uint8", a, b), ("int8", x, y)]


def test_a_non_vnni_kernel_is_caught_by_the_check():
    """onnxruntime's uint8 x int8 is exact exactly where the check says so: on this CPU the two agree."""
    k = products.KERNELS["u8s8"]
    a, b, _, _ = _extremes(700, np.random.default_rng(5))
    p, shift = k.uint8(a, b)
    right = np.array_equal(p.astype(np.int64) + shift[:, None], a.astype(np.int64) @ b.astype(np.int64).T)
    assert right == EXACT_HERE["u8s8"]


def test_the_vnni_kernel_s_shifts_are_exact_where_its_pair_sums_cannot_saturate():
    """u8s8's arithmetic (the bytes shifted by 128 and shifted back) checked on every CPU: with one side
    below 128 no 16-bit pair sum of u8 x s8 can exceed 2 x 127 x 128 = 32,512."""
    k = products.KERNELS["u8s8"]
    rng = np.random.default_rng(9)
    a, b = rng.integers(0, 128, (300, 128), dtype=np.uint8), rng.integers(0, 256, (310, 128), dtype=np.uint8)
    a[0], b[0], b[1] = 127, 255, 0
    p, shift = k.uint8(a, b)
    assert np.array_equal(p.astype(np.int64) + shift[:, None], a.astype(np.int64) @ b.astype(np.int64).T)
    x, y = rng.integers(-128, 0, (300, 64), dtype=np.int8), rng.integers(-128, 128, (310, 64), dtype=np.int8)
    x[0], y[0], y[1] = -1, -128, 127
    assert np.array_equal(k.int8(x, y), x.astype(np.int64) @ y.astype(np.int64).T)


@pytest.mark.parametrize("b_type", [2, 3])
def test_the_product_models_are_valid_onnx_models(b_type):
    onnx = pytest.importorskip("onnx")
    model = onnx.load_from_string(products.matmul_integer_model(b_type))
    onnx.checker.check_model(model, full_check=True)
    assert [n.op_type for n in model.graph.node] == ["MatMulInteger"]
    assert [i.type.tensor_type.elem_type for i in model.graph.input] == [onnx.TensorProto.UINT8, b_type]
    assert model.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.INT32


@pytest.mark.parametrize("forced", list(products.KERNELS), indirect=True)
def test_matches_of_stored_descriptors_are_those_of_their_float_products(forced):
    """uint8 RootSIFT and int8 XFeat take the integer products; the same values as float32 must give the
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
