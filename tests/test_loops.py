"""vpr.loops: loop closures over one traverse, judged by place or position."""

from pathlib import Path

import numpy as np
import pytest

from vpr.datasets.base import GeoImage
from vpr.errors import ConfigError
from vpr.index.record import ImageFeatures
from vpr.loops import (
    Candidate,
    SequenceRows,
    at_threshold,
    detect,
    local_contrast,
    loops_conf,
    precision_recall,
    revisits,
    stream_gate,
    tail_gate,
    truth_kind,
    window_limits,
)


def test_the_window_keeps_the_frames_just_before_out():
    assert window_limits(6, 2).tolist() == [0, 0, 0, 1, 2, 3]
    times = np.array([0.0, 1.0, 2.0, 10.0, 10.5, 30.0])
    # frames taken more than 5 s earlier: none for the first three, three for 10 s and 10.5 s, all five at 30
    assert window_limits(6, 0, times, 5.0).tolist() == [0, 0, 0, 3, 3, 5]


def test_bad_options_fail_by_name():
    with pytest.raises(ConfigError, match=r"loops window must be an integer >= 0, got -1"):
        loops_conf({"window": -1})
    with pytest.raises(
        ConfigError, match=r"unknown loop verifier 'orb'; valid: \{rootsift,xfeat,xfeat-ransac\}"
    ):
        loops_conf({"verifier": "orb"})
    with pytest.raises(ConfigError, match="unknown"):
        loops_conf({"windw": 3})
    with pytest.raises(ConfigError, match=r"loops sequence must be an integer >= 1, got 0"):
        loops_conf({"sequence": 0})
    with pytest.raises(ConfigError, match=r"loops min_similarity must be a number, got 'x'"):
        loops_conf({"min_similarity": "x"})


def _frames(places):
    return [GeoImage(path=Path(f"f{i}.png"), place=p) for i, p in enumerate(places)]


def test_revisits_by_place_with_a_tolerance_and_by_position():
    images = _frames(["a", "b", "c", "a", "x"])
    assert truth_kind(images) == "place"
    assert revisits(images, "place", 25.0, 0)[3] == {0}
    assert revisits(images, "place", 25.0, 1)[3] == {0, 1, 2, 4}  # neighbours of either 'a' frame
    near = [
        GeoImage(path=Path(f"p{i}"), lat=55.0 + d, lon=13.0) for i, d in enumerate([0.0, 0.01, 0.0001])
    ]  # 0 m, ~1.1 km, ~11 m
    assert truth_kind(near) == "position" and truth_kind(_frames([None, "a"])) is None
    assert revisits(near, "position", 25.0, 0) == [{2}, set(), {0}]


def test_precision_recall_over_the_inlier_threshold():
    truth = [set(), set(), {0}, {1}, set()]
    limits = np.array([0, 0, 1, 2, 3])
    cands = [
        Candidate(2, 0, 0.9, 80, True),  # right
        Candidate(3, 0, 0.8, 50, True),  # wrong (frame 1 is its place)
        Candidate(4, 1, 0.7, 20, False),  # wrong, and frame 4 has no revisit
    ]
    pr = precision_recall(cands, truth, limits)
    assert pr["with_revisit"] == 2 and pr["queries"] == 3
    assert [(p["min_inliers"], p["precision"], p["recall"]) for p in pr["curve"]] == [
        (80, 1.0, 0.5),
        (50, 0.5, 0.5),
        (20, 1 / 3, 0.5),
    ]
    assert pr["recall_at_100_precision"] == 0.5
    assert at_threshold(pr["curve"], 60) == {"min_inliers": 60, "precision": 1.0, "recall": 0.5}
    assert at_threshold(pr["curve"], 90)["recall"] == 0.0


def test_a_sequence_finds_the_revisit_one_frame_gets_wrong():
    """A second pass of 10 places whose frame 16 (place 6) looks more like place 2 on its own: the mean
    over the 4 frames ending at it points at place 6, and it is the mean of z-normalised rows."""
    rng = np.random.default_rng(0)
    first = rng.standard_normal((10, 32))
    second = first + 0.3 * rng.standard_normal((10, 32))
    second[6] = first[2] + 0.1 * rng.standard_normal(32)  # a frame that resembles another place
    x = np.concatenate([first, second]).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    limits = window_limits(20, 5)
    one, four = SequenceRows(x, 1, limits), SequenceRows(x, 4, limits)
    assert int(np.argmax(one.scores(16, 10))) == 2 and int(np.argmax(four.scores(16, 10))) == 6
    z = [
        (x[:l] @ x[q] - (x[:l] @ x[q]).mean()) / ((x[:l] @ x[q]).std() + 1e-6)
        for q, l in ((16, limits[16]), (15, limits[15]), (14, limits[14]), (13, limits[13]))
    ]
    want = np.mean([z[j][6 - j] for j in range(4)])
    assert four.scores(16, 10)[6] == pytest.approx(want, rel=1e-5)
    assert len(four.rows) <= 4  # only the last L rows are kept


def test_with_sequences_the_curve_is_over_the_similarity_of_verified_loops():
    truth = [set(), set(), {0}, {1}, set()]
    limits = np.array([0, 0, 1, 2, 3])
    cands = [
        Candidate(2, 0, 3.5, 15, True, True),  # right
        Candidate(3, 0, 2.0, 90, True, True),  # wrong: many inliers do not make it right
        Candidate(4, 1, 5.0, 3, False, False),  # never reported: it did not verify
    ]
    pr = precision_recall(cands, truth, limits, sequence=5)
    assert pr["queries"] == 3 and pr["with_revisit"] == 2
    assert [(p["min_similarity"], p["precision"], p["recall"]) for p in pr["curve"]] == [
        (3.5, 1.0, 0.5),
        (2.0, 0.5, 0.5),
    ]
    assert pr["recall_at_100_precision"] == 0.5
    assert at_threshold(pr["curve"], 3.0, "min_similarity")["precision"] == 1.0


def test_detect_verifies_the_shortlist_and_reports_only_verified_loops():
    rng = np.random.default_rng(0)
    pts = rng.random((200, 2)).astype(np.float32) * 600
    desc = rng.integers(-100, 100, (200, 64)).astype(np.int8)
    other = (
        rng.random((200, 2)).astype(np.float32) * 600,
        rng.integers(-100, 100, (200, 64)).astype(np.int8),
    )
    moved = (pts + np.float32([5, 3]), desc)  # the same scene, shifted: a revisit XFeat verifies

    def feats(x):
        return ImageFeatures(np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8), {}, x)

    features = [feats((pts, desc)), feats(other), feats(other), feats(moved)]
    learned = np.eye(4, dtype=np.float32)
    learned[3] = [0.6, 0.8, 0, 0]  # most similar to frame 1 (a false candidate), then frame 0
    single = {"sequence": 1, "gate": "fixed"}  # the constants' gate (4 frames: too few for the stream's)
    assert (
        loops_conf({**single, "verifier": "rootsift"}).min_inliers == 40
        and loops_conf(single).min_inliers == 100
    )
    # with sequences (the default, 10 frames) the sequence is the evidence and the inliers a lower check
    assert (
        loops_conf().sequence == 10
        and loops_conf().verifier == "xfeat"
        and loops_conf().min_similarity == 2.0
    )
    assert loops_conf(single).min_similarity is None
    assert loops_conf().min_inliers == 10 and loops_conf({"verifier": "rootsift"}).min_inliers == 20
    # XFeat with MAGSAC's inliers (the rule before) keeps its own thresholds
    assert loops_conf({"verifier": "xfeat-ransac"}).min_inliers == 50
    assert loops_conf({**single, "verifier": "xfeat-ransac"}).min_inliers == 100
    conf = loops_conf({**single, "window": 1, "shortlist": 2, "min_inliers": 30, "verifier": "xfeat"})
    out = detect(learned, features, conf, progress=False)
    assert [c.match for c in out[:2]] == [None, None]  # nothing outside the window yet
    last = out[3]
    assert last.match == 0 and last.loop and last.inliers >= 150  # verification overrules similarity
    assert not out[2].loop  # frame 2 vs frame 0: unrelated features
    with pytest.raises(ConfigError, match="XFeat features are missing"):
        detect(learned, [feats(None)] * 4, conf, progress=False)
    # MAGSAC's inliers on the same frames: the same loop (both count the copy's matches)
    ransac = detect(learned, features, loops_conf({**vars(conf), "verifier": "xfeat-ransac"}), progress=False)
    assert ransac[3].match == 0 and ransac[3].loop and not ransac[2].loop
    # with sequences the shortlist is verified in the sequence's order and the first that verifies is
    # the loop, not the one with the most inliers: frame 3's best sequence candidate (frame 1, a copy of
    # frame 3's scene with fewer points) verifies, so frame 0's larger count is not looked for
    features[1] = feats((pts[:120] + np.float32([2, 1]), desc[:120]))
    conf = loops_conf(
        {
            "window": 1,
            "shortlist": 2,
            "min_inliers": 30,
            "verifier": "xfeat",
            "sequence": 2,
            "min_similarity": 0.0,
            "gate": "fixed",
        }
    )
    last = detect(learned, features, conf, progress=False)[3]
    assert last.match == 1 and last.loop and 30 <= last.inliers <= 120


def test_local_contrast_finds_the_first_pass_under_a_second_pass_that_resembles_itself():
    """A second pass under other light: every frame of it shares a strong common component (winter), so
    a frame is more similar to any earlier frame of its own pass than to its place in the first pass.
    Each row z-normalised over all its candidates keeps that order; against its neighbours (SeqSLAM's
    local contrast), the first pass's place stands out and the sequence finds every revisit."""
    rng = np.random.default_rng(1)
    places = rng.standard_normal((120, 64))
    places = np.cumsum(places, axis=0) * 0.15 + rng.standard_normal((120, 64))  # neighbours look alike
    winter = 6.0 * rng.standard_normal(64)
    x = np.concatenate([places, places + winter + 0.8 * rng.standard_normal((120, 64))]).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    limits = window_limits(240, 10)
    found = {}
    for contrast in (0, 10):
        rows = SequenceRows(x, 10, limits, contrast)
        found[contrast] = sum(
            abs(int(np.argmax(rows.scores(q, int(limits[q])))) - (q - 120)) <= 1 for q in range(130, 240)
        )
    assert found[0] < 20 and found[10] >= 100, found
    flat = local_contrast(np.full(50, 0.7), 5)
    assert np.abs(flat).max() < 1e-3  # a uniformly similar stretch is not a peak


def test_the_tail_gate_is_the_exponential_quantile_an_a_contrario_test_needs():
    """Against the closed form: for a null X = 10 + Exp(scale 4), P(X >= k) = exp(-(k - 10) / 4), so the
    count where tests x P is the false alarms allowed is k = 10 + 4 ln(tests / false_alarms)."""
    x = 10 + np.random.default_rng(0).exponential(4.0, 200_000)
    for tests, fa in ((1_000, 1.0), (1_000, 0.1), (50_000, 1.0)):
        k, u, b = tail_gate(x, tests, fa)
        assert k == pytest.approx(10 + 4 * np.log(tests / fa), rel=0.01)
        assert u == pytest.approx(10 + 4 * np.log(10), rel=0.01) and b == pytest.approx(4.0, rel=0.02)
    assert tail_gate(x[:19], 1_000, 1.0)[0] == np.inf  # too few values to fit a tail: nothing passes
    # a stricter false-alarm rate, or more tests, is a higher gate
    assert tail_gate(x, 1_000, 0.1)[0] > tail_gate(x, 1_000, 1.0)[0] > tail_gate(x, 100, 1.0)[0]


def _stream(aliasing: bool, places: int = 60):
    """Two passes of `places` places (second pass: the first's points shifted, descriptors with noise)
    whose learned descriptors find the right frame but whose sequences never stand out (the corridor:
    every place looks alike). With aliasing, every frame also shows one repeated structure (the same 120
    points at the same positions): unrelated frames then share 120 consistent matches."""
    rng = np.random.default_rng(3)
    common = (
        rng.random((120, 2)).astype(np.float32) * 600,
        rng.integers(-100, 100, (120, 64)).astype(np.int8),
    )
    scenes = [
        (rng.random((200, 2)).astype(np.float32) * 600, rng.integers(-100, 100, (200, 64)).astype(np.int8))
        for _ in range(places)
    ]
    frames = []
    for second in (False, True):
        for pts, desc in scenes:
            if second:
                noise = rng.integers(-3, 4, desc.shape)
                pts, desc = pts + np.float32([7, 4]), np.clip(desc + noise, -127, 127).astype(np.int8)
            if aliasing:
                pts, desc = np.concatenate([pts, common[0]]), np.concatenate([desc, common[1]])
            frames.append(
                ImageFeatures(np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8), {}, (pts, desc))
            )
    base = rng.standard_normal((places, 32))
    learned = np.concatenate([base, base + 0.3 * rng.standard_normal((places, 32))]).astype(np.float32)
    learned /= np.linalg.norm(learned, axis=1, keepdims=True)
    truth = [{i + places} if i < places else {i - places} for i in range(2 * places)]
    return learned, frames, truth


@pytest.mark.parametrize("aliasing", [False, True], ids=["corridor", "aliasing"])
def test_the_streams_gate_closes_the_loops_geometry_makes_certain_and_no_others(aliasing):
    """A sequence similarity the corridor never reaches (min_similarity 50) leaves the fixed gate with no
    loop; the stream's gate closes every revisit (200 matches against a background of a few, or of the
    repeated structure's 120) and nothing else, whatever the background is. A single-frame fixed gate at
    100 inliers closes every unrelated pair of the aliased stream instead."""
    learned, frames, truth = _stream(aliasing)
    base = {"window": 10, "min_similarity": 50.0}
    limits = window_limits(len(learned), 10)
    fixed = detect(learned, frames, loops_conf({**base, "gate": "fixed"}), limits, progress=False)
    assert not any(c.loop for c in fixed)
    conf = loops_conf(base)
    cands = detect(learned, frames, conf, limits, progress=False)
    right = [c for c in cands if c.loop and c.match in truth[c.query]]
    assert len(right) >= 57 and all(c.route == "geometry" and c.inliers >= 190 for c in right)
    assert sum(c.loop for c in cands) == len(right)  # precision 1: no false loop
    from vpr.loops import collect

    gate = stream_gate(collect(learned, frames, conf, limits, progress=False), conf)
    assert (120 < gate.inliers < 190) if aliasing else (gate.inliers < 60), gate
    assert "geometry alone closes a loop at >=" in gate.describe("xfeat")
    pr = precision_recall(cands, truth, limits, conf.sequence)
    here = at_threshold(pr["curve"], 1.0, "strength")
    assert here["precision"] == 1.0 and here["recall"] >= 57 / 60
    if aliasing:
        single = detect(
            learned,
            frames,
            loops_conf({"window": 10, "sequence": 1, "gate": "fixed"}),
            limits,
            progress=False,
        )
        wrong = [c for c in single if c.loop and c.match not in truth[c.query]]
        assert len(wrong) >= 30  # the constant that held on the dev streams
        alone = detect(learned, frames, loops_conf({"window": 10, "sequence": 1}), limits, progress=False)
        assert {c.query for c in alone if c.loop} >= {c.query for c in right}
        assert all(c.match in truth[c.query] for c in alone if c.loop)
