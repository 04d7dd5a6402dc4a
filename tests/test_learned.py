"""The default learned global descriptor, weighted fusion and decisive re-ranking (issue 13)."""

import cv2
import numpy as np
import pytest

from vpr.netvlad import gem_grid, gem_pyramid, is_grey, l2n, resize_long_side
from vpr.retrieval import decisive_winner, rrf
from vpr.verify import AUTO_MIN_WORDS, resolve_mode

from .conftest import shared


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


def test_weighted_rrf_hand_computed():
    s, ids = rrf([np.array([5, 7]), np.array([7, 9])], k=10, weights=[1.0, 0.25])
    # 5: 1/11; 7: 1/12 + 0.25/11; 9: 0.25/12
    assert ids.tolist() == [7, 5, 9]
    np.testing.assert_allclose(s, [1 / 12 + 0.25 / 11, 1 / 11, 0.25 / 12], rtol=1e-6)
    s, ids = rrf([np.array([3]), np.array([1])])  # equal scores: the lower id first
    assert ids.tolist() == [1, 3]


@pytest.mark.parametrize(
    "inliers, expected",
    [
        ([0, 40, 10], 1),  # decisive: >= 12 and >= 1.5x every other
        ([30, 40, 10], None),  # 40 < 1.5 x 30: contested, the retrieval order stands
        ([20, 11, 3], 0),  # the top-1 itself is decisive: nothing moves
        ([5, 11, 3], None),  # nothing reaches 12 inliers
        ([0, 18, 18], None),  # a tie is not decisive
        ([], None),
    ],
)
def test_decisive_winner(inliers, expected):
    assert decisive_winner(inliers, 12, 1.5) == expected


def test_verification_mode_follows_the_vocabulary():
    assert resolve_mode("auto", AUTO_MIN_WORDS - 1, True) == "descriptors"
    assert resolve_mode("auto", AUTO_MIN_WORDS - 1, False) == "words"  # words-only index
    assert resolve_mode("auto", 65536, True) == "words"
    assert resolve_mode("descriptors", 65536, True) == "descriptors"


def test_neighbouring_views_support_the_winner_rather_than_contest_it():
    # 40 inliers beat 30 only if the 30 comes from elsewhere: a view 10 m away is the same place
    latlon = np.array([[55.0, 13.0], [55.0, 13.0001], [np.nan, np.nan]])  # 0 and 1 are ~6 m apart
    assert decisive_winner([30, 40, 5], 12, 1.5, latlon) == 1
    far = np.array([[55.0, 13.0], [55.01, 13.0], [np.nan, np.nan]])  # ~1.1 km apart: a rival
    assert decisive_winner([30, 40, 5], 12, 1.5, far) is None
    assert decisive_winner([30, 40, 5], 12, 1.5) is None  # no positions: every other is a rival


def test_abstention_names_missing_positions_rather_than_weak_geometry():
    from vpr.retrieval import Match, estimate_position

    matches = [Match(1, "a.jpg", None, None, 0.9, inliers=40), Match(2, "b.jpg", None, None, 0.8, inliers=5)]
    est, reason = estimate_position(matches, 12)
    assert est is None and reason == "1 candidates verified, but none has a position (lat/lon) in the index"
    est, reason = estimate_position([Match(2, "b.jpg", 55.0, 13.0, 0.8, inliers=5)], 12)
    assert est is None and reason == "no candidate verified with >= 12 inliers"


def test_fused_answer_does_not_depend_on_how_many_results_are_asked_for(city_index, city):
    from vpr.datasets import load_dataset
    from vpr.images import read_image
    from vpr.index import Index
    from vpr.retrieval import Retriever

    r = Retriever(Index.load(city_index))
    for q in load_dataset(city).queries[:8]:
        qf, _ = r.encode(read_image(q.path))
        ten = r.shortlist(qf, "fused", 10)[1].tolist()
        assert r.shortlist(qf, "fused", 1)[1].tolist() == ten[:1]
        assert r.shortlist(qf, "fused", 50)[1].tolist()[:10] == ten  # the re-ranking path's depth


def test_real_sets_reach_the_targets_with_the_default_index(tmp_path):
    """fordham_places R@1 >= 16/17 and gardens_point_sample R@5 >= 0.9 with `vpr index` defaults."""
    from vpr import config
    from vpr.datasets import load_dataset
    from vpr.evaluate import main as evaluate
    from vpr.index import build

    targets = {"fordham_places": ("manifest.csv", 16 / 17, "1"), "gardens_point_sample": ("", 0.9, "5")}
    for name, (manifest, target, n) in targets.items():
        ds = load_dataset(shared(name) / manifest, None if manifest else "places")
        build.main(config.resolve("default"), ds, tmp_path / name)
        report = evaluate(tmp_path / name, ds, tmp_path / f"{name}.eval", recall_values=(1, 5))
        got = {(r["method"], r["stage"]): r["recall"][n] for r in report["results"]}
        assert got[("fused", "rerank")] >= target - 1e-9, (name, got)
        assert got[("fused", "rerank")] >= got[("fused", "ann")]  # re-ranking never lowers it
