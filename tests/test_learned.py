"""vpr.learned: GeM pooling, the pyramid, resizing, colour detection."""

import cv2
import numpy as np
import pytest

from vpr.learned import gem_grid, gem_pyramid, is_grey, l2n, resize_long_side


def test_gem_grid_against_a_hand_computed_map():
    fmap = np.zeros((2, 2, 4), np.float32)
    fmap[0] = [[1, 1, 2, 2], [1, 1, 2, 2]]
    fmap[1] = [[0, 0, 3, 3], [0, 0, 3, 3]]
    left, right = gem_grid(fmap, 1, 2).reshape(2, 2)
    # a constant cell's GeM is the constant (1e-6 is the clamp of the zeros), each cell L2-normalised
    np.testing.assert_allclose(left, l2n(np.array([1.0, 1e-6])), rtol=1e-5)
    np.testing.assert_allclose(right, l2n(np.array([2.0, 3.0])), rtol=1e-6)
    # GeM p=3 of [1, 2] is the cube root of the mean of cubes
    two = np.array([[[1.0, 2.0]]], np.float32)
    assert gem_grid(two, 1, 1, p=3)[0] == pytest.approx(1.0)  # one channel: normalised to 1
    assert gem_grid(np.concatenate([two, two * 0 + 1]), 1, 1)[0] / gem_grid(
        np.concatenate([two, two * 0 + 1]), 1, 1
    )[1] == pytest.approx(((1 + 8) / 2) ** (1 / 3))
    # a map smaller than the grid still gives every cell
    assert gem_grid(np.ones((3, 1, 1), np.float32), 2, 3).shape == (18,)


def test_pyramid_cosine_is_the_weighted_mean_of_the_parts():
    rng = np.random.default_rng(0)
    parts = [{"grid": [2, 2], "weight": 1.0}, {"grid": [1, 1], "weight": 0.5}]
    a = [rng.random((4, 6, 8), np.float32), rng.random((3, 3, 4), np.float32)]
    b = [rng.random((4, 6, 8), np.float32), rng.random((3, 3, 4), np.float32)]
    da, db = gem_pyramid(a, parts), gem_pyramid(b, parts)
    cos = [float(l2n(gem_grid(x, *p["grid"])) @ l2n(gem_grid(y, *p["grid"]))) for x, y, p in zip(a, b, parts)]
    assert float(da @ db) == pytest.approx((1.0 * cos[0] + 0.5 * cos[1]) / 1.5, rel=1e-5)
    assert np.linalg.norm(da) == pytest.approx(1.0, rel=1e-5)


def test_resize_keeps_the_aspect_and_upsamples_tiny_frames():
    assert resize_long_side(np.zeros((32, 64, 3), np.uint8), 320).shape == (160, 320, 3)  # Nordland
    assert resize_long_side(np.zeros((1024, 768, 3), np.uint8), 320).shape == (320, 240, 3)  # portrait


def test_grey_images_are_told_apart_from_colour():
    grey = np.full((40, 40), 120, np.uint8)
    assert is_grey(grey) and is_grey(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    colour = np.zeros((40, 40, 3), np.uint8)
    colour[..., 2] = 200
    assert not is_grey(colour)
