"""training.whitening: the learned whitening discounts what varies between matching descriptors; the head
that carries it (and the cells' weights) through the model file."""

import numpy as np
import pytest

from training import whitening
from vpr.errors import ConfigError
from vpr.head import Head, decode_head, encode_head, whiten
from vpr.learned import pool_cells


def _seasons(rng, places: int, dim: int = 48):
    """Unit descriptors of places seen twice: in summer, and in winter, where a few shared directions
    (snow, low sun) change by more than two places differ."""
    base = rng.standard_normal((places, dim))
    nuisance = rng.standard_normal((4, dim)) * 3.0
    winter = base + rng.standard_normal((places, 4)) @ nuisance + 0.3 * rng.standard_normal((places, dim))
    unit = [x / np.linalg.norm(x, axis=1, keepdims=True) for x in (base, winter)]
    return unit[0].astype(np.float32), unit[1].astype(np.float32)


def _r1(db: np.ndarray, q: np.ndarray) -> float:
    return float(np.mean(np.argmax(q @ db.T, axis=1) == np.arange(len(q))))


def test_whitening_fitted_on_training_pairs_raises_recall_on_other_places():
    rng = np.random.default_rng(0)
    summer, winter = _seasons(rng, 400)
    train, held = slice(0, 200), slice(200, 400)
    fits = whitening.fit(winter[train] - summer[train], np.concatenate([summer[train], winter[train]]))
    assert sorted(fits) == sorted(whitening.SHRINKAGE)
    before = _r1(summer[held], winter[held])
    for mean, proj in fits.values():
        assert proj.shape == (48, 48) and mean.shape == (48,)  # every dimension kept
        db, q = whiten(summer[held], mean, proj), whiten(winter[held], mean, proj)
        np.testing.assert_allclose(np.linalg.norm(db, axis=1), 1.0, atol=1e-5)
        assert _r1(db, q) >= before + 0.15, (_r1(db, q), before)


def test_a_head_with_its_whitening_round_trips_through_the_model_file(tmp_path):
    parts = [{"grid": [1, 2], "channels": 3, "weight": 1.0}]
    rng = np.random.default_rng(1)
    head = Head(
        [np.eye(3, dtype=np.float32)], rng.standard_normal(6).astype(np.float32), np.eye(6, dtype=np.float32)
    )
    back = decode_head(encode_head(head), parts, tmp_path / "m.onnx")
    np.testing.assert_array_equal(back.whiten, head.whiten)
    np.testing.assert_array_equal(back.mean, head.mean)
    cells = [rng.random((2, 3)).astype(np.float32)]
    plain = pool_cells(cells, parts, Head(head.maps))
    want = (plain - head.mean) / np.linalg.norm(plain - head.mean)
    np.testing.assert_allclose(pool_cells(cells, parts, back), want, atol=1e-6)
    wrong = Head(head.maps, head.mean, np.eye(5, dtype=np.float32))
    with pytest.raises(ConfigError, match=r"m.onnx: a whitening of shape \(6,\) and \(5, 5\) for a 6-d"):
        decode_head(encode_head(wrong), parts, tmp_path / "m.onnx")


def test_cell_weights_round_trip_and_a_cell_weighed_zero_counts_for_nothing(tmp_path):
    parts = [{"grid": [1, 2], "channels": 3, "weight": 1.0}, {"grid": [1, 1], "channels": 2, "weight": 2.0}]
    rng = np.random.default_rng(2)
    maps = [np.eye(3, dtype=np.float32), np.eye(2, dtype=np.float32)]
    head = Head(
        maps,
        cell_weights=[np.array([1.0, 1e-9], np.float32), np.ones(1, np.float32)],
        part_weights=np.array([1.0, 2**-0.5], np.float32),
    )
    back = decode_head(encode_head(head), parts, tmp_path / "m.onnx")
    np.testing.assert_array_equal(back.part_weights, head.part_weights)
    a = [rng.random((2, 3)).astype(np.float32), rng.random((1, 2)).astype(np.float32)]
    b = [np.stack([a[0][0], rng.random(3).astype(np.float32)]), a[1]]  # the second cell changed alone
    np.testing.assert_allclose(pool_cells(a, parts, back), pool_cells(b, parts, back), atol=1e-6)
    assert not np.allclose(pool_cells(a, parts), pool_cells(b, parts), atol=1e-3)  # it counted before
    # learned weights 1 and 1/sqrt(2) on the parts' sqrt(weight) 1 and sqrt(2): equal shares of the descriptor
    d = pool_cells(a, parts, back)
    assert np.linalg.norm(d[:6]) == pytest.approx(np.linalg.norm(d[6:]), rel=1e-5)
    wrong = Head(maps, cell_weights=[np.ones(3, np.float32), np.ones(1, np.float32)], part_weights=np.ones(2))
    with pytest.raises(ConfigError, match=r"m.onnx: cell and part weights of shapes \(3,\), \(1,\), \(2,\)"):
        decode_head(encode_head(wrong), parts, tmp_path / "m.onnx")
    negative = Head(maps, cell_weights=[np.array([1.0, -1.0]), np.ones(1)], part_weights=np.ones(2))
    with pytest.raises(ConfigError, match="m.onnx: a cell or part weight that is not a positive number"):
        decode_head(encode_head(negative), parts, tmp_path / "m.onnx")
