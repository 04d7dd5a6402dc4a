"""vpr.verify: matching and RANSAC on real and degenerate inputs."""

import numpy as np
import pytest

from tests.helpers import shared
from vpr import config
from vpr.datasets import load_dataset
from vpr.datasets.exif import list_images
from vpr.errors import ConfigError
from vpr.features import get_extractor
from vpr.images import read_gray
from vpr.index import Index
from vpr.rerank import Match, estimate_position
from vpr.retrieval import Retriever
from vpr.verify import (
    AUTO_MIN_WORDS,
    OnceWords,
    match_mnn_ratio,
    match_mnn_ratio_many,
    match_words,
    ransac,
    resolve_mode,
    verify_conf,
    verify_pair,
)
from vpr.vocab import TreeVocabulary

OVERLAPPING = [(0, 5), (2, 7), (3, 9), (6, 8), (8, 9), (0, 8)]


@pytest.fixture(scope="module", params=["default", "accurate"])
def real_features(request):
    """Features of the 10 Sacre Coeur photos + 4 unrelated Lund frames with a preset's extractor, and words
    from a vocabulary trained on them (64^2 words for default's ~900 keypoints per image, 128^2 for
    accurate's 2000)."""
    sc, lund = list_images(shared("sacre_coeur")), list_images(shared("lund"))[:4]
    fconf = config.resolve(request.param)["features"]
    ex = get_extractor(fconf["name"], {k: v for k, v in fconf.items() if k != "name"})
    feats = [ex(read_gray(p)) for p in sc + lund]
    k = 64 if request.param == "default" else 128
    voc = TreeVocabulary.train(np.concatenate([f.desc for f in feats]), k, k)
    return request.param, feats, [voc.assign(f.desc) for f in feats], len(sc)


# (preset, matching mode) -> (how many of the 6 overlapping pairs verify, median inliers of those 6).
# Wide-baseline tourist photos are where the accurate preset's smallest-scale keypoints pay: about 2x
# the inliers, and words mode verifies every pair, while default's halved keypoints leave 2 hard pairs
# below min_inliers in words mode (measured default: descriptors median 95-98, words [7, 67, 35, 46, 77, 6];
# accurate: descriptors median 220, words median 74).
EXPECTED = {
    ("default", "descriptors"): (6, 60),
    ("default", "words"): (4, 30),
    ("accurate", "descriptors"): (6, 150),
    ("accurate", "words"): (6, 50),
}


def test_verification_mode_follows_the_vocabulary():
    assert resolve_mode("auto", AUTO_MIN_WORDS - 1, True) == "descriptors"
    assert resolve_mode("auto", AUTO_MIN_WORDS - 1, False) == "words"  # words-only index
    assert resolve_mode("auto", 65536, True) == "words"
    assert resolve_mode("descriptors", 65536, True) == "descriptors"


@pytest.mark.parametrize("mode", ["descriptors", "words"])
def test_sacre_coeur_vs_unrelated(real_features, mode):
    preset, feats, words, n_sc = real_features
    conf = verify_conf({"mode": mode})
    verified_min, median_min = EXPECTED[(preset, mode)]

    def inliers(i, j):
        return verify_pair(
            feats[i].kpts, feats[j].kpts, conf, feats[i].desc, feats[j].desc, words[i], words[j]
        ).num_inliers

    same = [inliers(i, j) for i, j in OVERLAPPING]
    unrelated = [inliers(i, j) for i in range(n_sc) for j in range(n_sc, len(feats))]
    assert sum(n >= conf.min_inliers for n in same) >= verified_min and np.median(same) >= median_min, same
    assert max(unrelated) < conf.min_inliers, unrelated
    assert np.median(same) > 5 * np.median(unrelated)


def test_word_matches_pair_the_words_seen_once_in_each_image_in_word_order():
    q = np.array([7, 3, 9, 3, 5, 11, 2])  # 3 twice: bursty, left out
    db = np.array([5, 9, 9, 2, 7, 40, 11, 11])  # 9 and 11 twice
    expected = np.array([[6, 3], [4, 0], [0, 4]])  # words 2, 5, 7: (query keypoint, database keypoint)
    assert np.array_equal(match_words(q, db), expected)
    once = OnceWords.of(q)  # the query's side, made once per query
    assert once.words.tolist() == [2, 5, 7, 9, 11] and once.index.tolist() == [6, 4, 0, 2, 5]
    assert np.array_equal(match_words(once, db), expected)
    assert match_words(once, np.array([3, 3, 40])).shape == (0, 2)
    assert match_words(OnceWords.of(np.array([1, 1])), db).shape == (0, 2)


def test_degenerate_inputs():
    conf = verify_conf({"mode": "descriptors"})
    empty_k, empty_d = np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32)
    k = np.random.default_rng(0).random((50, 4)).astype(np.float32) * 100
    d = np.random.default_rng(1).random((50, 128)).astype(np.float32)
    assert match_mnn_ratio(empty_d, d).shape == (0, 2) and match_mnn_ratio(d, empty_d).shape == (0, 2)
    assert match_words(np.zeros(0, np.int32), np.arange(5)).shape == (0, 2)
    v = verify_pair(empty_k, k, conf, empty_d, d)
    assert v.num_inliers == 0 and v.model is None
    three = np.array([[0, 0], [1, 1], [2, 2]])
    assert ransac(k, k, three, conf).num_inliers == 0  # fewer than the 4 a homography needs
    fconf = verify_conf({"model": "fundamental"})
    assert ransac(k, k, np.stack([np.arange(7)] * 2, 1), fconf).num_inliers == 0  # F needs 8
    same_point = np.zeros((20, 4), np.float32)
    assert ransac(same_point, same_point, np.stack([np.arange(20)] * 2, 1), conf).num_inliers == 0
    with pytest.raises(
        ConfigError, match=r"unknown geometric model .affine.; valid: \{homography,fundamental\}"
    ):
        verify_conf({"model": "affine"})
    assert estimate_position([], 12) == (None, "no candidate verified with >= 12 inliers")
    weak = [Match(0, "a", 55.0, 13.0, 0.9, inliers=5)]
    assert estimate_position(weak, 12)[0] is None  # abstains instead of a confident wrong place


def test_empty_shortlist_and_fundamental(city_index, city):
    retriever = Retriever(Index.load(city_index), {"verification": {"model": "fundamental"}})
    qf, _ = retriever.encode(read_gray(load_dataset(city).queries[5].path))
    assert retriever.rerank(qf, (np.zeros(0), np.zeros(0, np.int64)), 50).matches == []
    res = retriever.query(read_gray(load_dataset(city).queries[5].path), return_inliers=True)
    best = res.matches[0]
    assert best.id == 5 and best.verification.model.shape == (3, 3)
    assert (
        best.verification.inliers.sum() == best.inliers >= 30
        and len(best.verification.matches) >= best.inliers
    )


def test_mutual_nearest_neighbours_with_ratio_equal_a_brute_force_reference():
    rng = np.random.default_rng(3)
    d0 = rng.random((60, 16)).astype(np.float32)
    d1 = np.concatenate([d0[:30] + 0.01 * rng.random((30, 16)), rng.random((50, 16))]).astype(np.float32)
    dist = ((d0[:, None] - d1[None]) ** 2).sum(-1)
    expected = []
    for i in range(len(d0)):
        order = np.argsort(dist[i])
        j, second = order[0], order[1]
        mutual = np.argmin(dist[:, j]) == i
        if mutual and dist[i, j] <= 0.85**2 * dist[i, second]:
            expected.append((i, j))
    got = match_mnn_ratio(d0, d1, 0.85)
    assert [tuple(m) for m in got.tolist()] == expected and len(expected) >= 25


def test_mutual_nearest_neighbours_of_stored_rootsift_are_exact():
    """Integer descriptors as stored (uint8, norm ~512): the float32 product gives exactly the matches of
    an exact integer search, near-equal distances included."""
    rng = np.random.default_rng(4)
    d0 = rng.integers(0, 90, (300, 128)).astype(np.uint8)
    noise = rng.integers(-3, 4, (150, 128))
    d1 = np.concatenate([np.clip(d0[:150].astype(int) + noise, 0, 255), rng.integers(0, 90, (200, 128))])
    d1 = d1.astype(np.uint8)
    dist = ((d0[:, None].astype(np.int64) - d1[None].astype(np.int64)) ** 2).sum(-1)
    expected = []
    for i in range(len(d0)):
        j, second = np.argsort(dist[i], kind="stable")[:2]
        if np.argmin(dist[:, j]) == i and dist[i, j] <= 0.85**2 * dist[i, second]:
            expected.append((i, j))
    got = match_mnn_ratio(d0, d1, 0.85)
    assert [tuple(m) for m in got.tolist()] == expected and len(expected) >= 140


def test_small_sets_matched_in_one_product_get_each_pair_s_own_matches():
    """match_mnn_ratio_many: the matches of every pair alone, sets of 0, 1 and 2 descriptors included
    (fewer than 2 never match), repeated rows and float inputs too."""
    rng = np.random.default_rng(12)
    matched = 0
    for trial in range(60):
        hi = [3, 40, 256][trial % 3]
        query = rng.integers(0, hi, (int(rng.integers(1, 50)), 128)).astype(np.uint8)
        others = [rng.integers(0, hi, (int(n), 128)).astype(np.uint8) for n in rng.choice([0, 1, 2, 30], 12)]
        for d in others[::3]:
            d[: min(len(d), len(query))] = query[: len(d)]
        if trial % 5 == 0:
            query, others = query.astype(np.float32), [d.astype(np.float32) for d in others]
        got = match_mnn_ratio_many(query, others)
        assert all(np.array_equal(g, match_mnn_ratio(query, d)) for g, d in zip(got, others))
        assert all(len(g) == 0 for g, d in zip(got, others) if len(d) < 2)
        matched += sum(len(g) for g in got)
    assert matched >= 500


def test_a_shortlist_of_small_sets_verifies_as_pair_by_pair(city_index, city, monkeypatch):
    """Retriever.verify matches the whole shortlist in one product when it is small (SMALL_PRODUCT):
    the same matches and inliers, candidate by candidate, as one pair at a time."""
    import vpr.rerank

    retriever = Retriever(Index.load(city_index), {"verification": {"mode": "descriptors"}})
    qf, _ = retriever.encode(read_gray(load_dataset(city).queries[3].path))
    positions = np.arange(20)
    monkeypatch.setattr(vpr.rerank, "SMALL_PRODUCT", 0)
    alone, _ = retriever.verify(qf, positions)
    monkeypatch.setattr(vpr.rerank, "SMALL_PRODUCT", 10**9)
    together, _ = retriever.verify(qf, positions)
    assert [v.num_inliers for v in together] == [v.num_inliers for v in alone]
    assert all(np.array_equal(a.matches, b.matches) for a, b in zip(alone, together))
    assert max(v.num_inliers for v in together) >= 30


def _two_views(seed: int, noise_px: float = 1.2, n: int = 150, outliers: int = 150):
    """Matches of n 3D points seen by two cameras (general scene: a fundamental matrix), with Gaussian
    noise of noise_px on every point, then outliers random matches."""
    import cv2

    rng = np.random.default_rng(seed)
    x = np.c_[rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(8, 20, n)]
    k = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]])

    def project(r, t):
        p = (k @ (r @ x.T + t[:, None])).T
        return p[:, :2] / p[:, 2:]

    r2, _ = cv2.Rodrigues(np.array([0.05, 0.2, 0.02]))
    p0 = project(np.eye(3), np.zeros(3)) + rng.normal(0, noise_px, (n, 2))
    p1 = project(r2, np.array([1.0, 0.1, 0.2])) + rng.normal(0, noise_px, (n, 2))
    q0 = np.r_[p0, rng.uniform(0, 640, (outliers, 2))]
    q1 = np.r_[p1, rng.uniform(0, 480, (outliers, 2))]
    return q0, q1, np.c_[np.arange(n + outliers), np.arange(n + outliers)]


def test_verification_is_magsac_keeping_the_true_matches_a_hard_threshold_loses():
    """Issue 55 item 4: replacing MAGSAC++ by plain RANSAC passed the suite. Against an independent
    contrast (OpenCV's plain RANSAC at the same 2 px threshold): with 1.2 px noise on every point, MAGSAC++'s
    marginalisation over the noise scale keeps at least 5/6 of the 150 true matches on each of 5 scenes,
    where a hard threshold keeps fewer on every one; both keep almost no outlier."""
    import cv2

    from vpr.verify import ransac, verify_conf

    conf = verify_conf({"model": "fundamental", "threshold_px": 2.0})
    for seed in range(5):
        q0, q1, m = _two_views(seed)
        v = ransac(q0, q1, m, conf)
        assert v.inliers[:150].sum() >= 125 and v.inliers[150:].sum() <= 10, (seed, v.inliers[:150].sum())
        _, mask = cv2.findFundamentalMat(q0, q1, cv2.RANSAC, 2.0, 0.999, 2000)
        assert mask.ravel()[:150].sum() < 125, seed  # the contrast: the rule the claim is about
