"""vpr.sequence: traverse order and sequence matching against hand-built traverses."""

from pathlib import Path

import numpy as np

from vpr.datasets import GeoImage
from vpr.sequence import SequenceMatcher, traverse_order


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _route(n=100, dim=48, seed=0):
    return _unit(np.random.default_rng(seed).normal(size=(n, dim))).astype(np.float32)


def _confused(db, truth, seed=1, weight=0.55):
    """Query frames that look more like a random other frame than like their own (single-image wrong)."""
    rng = np.random.default_rng(seed)
    decoys = rng.integers(0, len(db), len(truth))
    return _unit(weight * db[truth] + 0.8 * db[decoys] + 0.05 * rng.normal(size=(len(truth), db.shape[1])))


def _run(matcher, frames):
    stream = matcher.stream()
    return [int(stream.top(f, 1)[1][0]) for f in frames]


def test_a_sequence_resolves_what_single_frames_cannot():
    db = _route()
    truth = np.arange(40, 70)
    frames = _confused(db, truth)
    single = (frames @ db.T).argmax(1)
    assert (single == truth).mean() < 0.2  # each frame alone is fooled by its decoy
    m = SequenceMatcher(db, np.arange(100), np.zeros(100, int), {"length": 10})
    found = np.array(_run(m, frames))
    assert (found[9:] == truth[9:]).mean() >= 0.95  # once 10 frames are in, the run is unambiguous


def test_half_and_double_speed_are_followed():
    db = _route()
    m = SequenceMatcher(db, np.arange(100), np.zeros(100, int), {"length": 10})
    for truth in (40 + np.arange(40) // 2, 10 + 2 * np.arange(40)):  # half speed, double speed
        found = np.array(_run(m, _confused(db, truth, seed=3)))
        assert (np.abs(found[9:] - truth[9:]) <= 1).mean() >= 0.9


def test_a_query_that_starts_before_the_database_route_is_found_once_on_it():
    db = _route()
    off_route = _unit(np.random.default_rng(5).normal(size=(6, db.shape[1])))  # not in the database
    truth = np.arange(0, 20)
    frames = np.concatenate([off_route, _confused(db, truth, seed=6)])
    m = SequenceMatcher(db, np.arange(100), np.zeros(100, int), {"length": 10})
    found = np.array(_run(m, frames))[6:]
    assert (found[8:] == truth[8:]).mean() >= 0.9  # lines that run off the route's start still count


def test_several_traverses_stay_separate_sequences():
    db = _route()
    traverse = np.repeat([0, 1], 50)  # two drives: positions 0-49 and 50-99
    order = np.r_[np.arange(50, 100), np.arange(0, 50)]  # listed second drive first: order is by traverse
    m = SequenceMatcher(db, order, traverse, {"length": 10, "velocities": [1.0]})
    assert m.start.tolist() == [0] * 50 + [50] * 50
    truth = np.arange(50, 62)  # the start of the second drive
    found = np.array(_run(m, _confused(db, truth, seed=7)))
    assert (found[9:] == truth[9:]).all()


def test_traverse_order_by_timestamp_frame_number_or_name():
    def im(path, stamp=None):
        return GeoImage(Path(path), timestamp=stamp)

    frames = [im("a/f10.jpg"), im("a/f2.jpg"), im("b/f1.jpg"), im("a/f1.jpg")]
    order, how = traverse_order(frames)
    assert how == "frame number" and order.tolist() == [3, 1, 0, 2]  # a: 1, 2, 10; then b
    stamped = [im("x/b.jpg", "2024-01-01T10:00:02"), im("x/a.jpg", "2024-01-01T10:00:01")]
    assert traverse_order(stamped)[1] == "timestamp"
    assert traverse_order(stamped)[0].tolist() == [1, 0]
    named = [im("x/b.jpg"), im("x/a.jpg")]
    assert traverse_order(named)[0].tolist() == [1, 0] and traverse_order(named)[1] == "file name"
    bench = [
        im("q/@1@2@33@U@55@13@s1p000012@@90@@@@@q@.jpg"),
        im("q/@9@9@33@U@55@13@s1p000003@@10@@@@@q@.jpg"),
    ]
    assert traverse_order(bench)[0].tolist() == [1, 0]  # the pano id's number, not the heading


def test_sequence_scores_equal_a_brute_force_reference():
    """SequenceMatcher.score against loops over every database frame, velocity and step: the mean of
    the query rows along the line back from the frame, never crossing into another traverse."""
    rng = np.random.default_rng(5)
    n, velocities = 40, [0.5, 1.0, 2.0]
    traverse = np.array([0] * 25 + [1] * 15)  # two traverses, positions already in traverse order
    m = SequenceMatcher(np.eye(n, 8, dtype=np.float32), np.arange(n), traverse, {"velocities": velocities})
    rows = [rng.normal(size=n).astype(np.float32) for _ in range(6)]  # oldest first
    start = np.where(traverse == 0, 0, 25)
    expected = np.full(n, -np.inf)
    for j in range(n):
        for v in velocities:
            line = [
                row[j - round(v * k)] for k, row in enumerate(reversed(rows)) if j - round(v * k) >= start[j]
            ]
            expected[j] = max(expected[j], np.mean(line))
    np.testing.assert_allclose(m.score(rows), expected, rtol=1e-5, atol=1e-6)
