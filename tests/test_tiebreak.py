"""vpr.tiebreak: XFeat geometry decides among the learned descriptor's near-ties, never beyond them."""

import json

import numpy as np
import pytest

from vpr.datasets import load_dataset
from vpr.features.evidence import consistent_mask, evidence_count, evidence_matches, xfeat_inliers
from vpr.images import read_image
from vpr.index import Index, additions
from vpr.index.compact import main as compact
from vpr.options import default_conf
from vpr.retrieval import Retriever
from vpr.tiebreak import break_ties, confirmed, near_ties, pick, tie_break


def test_near_ties_are_within_the_margin_of_the_first():
    sims = np.array([0.90, 0.895, 0.892, 0.91, 0.85])
    assert near_ties(sims, sigma=0.01, margin_sigma=1.0).tolist() == [0, 1, 2, 3]
    assert near_ties(sims, sigma=0.01, margin_sigma=0.25).tolist() == [0, 3]


def test_pick_needs_enough_inliers_and_more_than_the_first():
    ties = np.array([0, 1, 2])
    assert pick(np.array([40, 90, 60, 500]), ties, 12) == 1  # 500 is not a near-tie
    assert pick(np.array([40, 40, 30]), ties, 12) is None  # equal: the retrieval order stands
    assert pick(np.array([3, 10, 11]), ties, 12) is None  # too few to mean anything
    assert pick(np.array([90, 40, 60]), ties, 12) is None  # the first is already the best
    assert pick(np.array([40, 48, 30]), ties, 12, ratio=1.2) is None  # not more than 1.2 x the first's
    assert pick(np.array([40, 49, 30]), ties, 12, ratio=1.2) == 1


def test_a_promotion_must_hold_in_every_further_fit():
    """confirmed asks fits - 1 more fits (seeds 1, 2, ...) of the promoted candidate and the top-1; one
    fit where the promoted one falls below min_inliers or to the top-1's count undoes the promotion."""
    asked = []

    def refit(table):
        return lambda i, seed: asked.append((i, seed)) or table[seed][i]

    steady = {1: {0: 20, 2: 40}, 2: {0: 22, 2: 38}}
    assert confirmed(refit(steady), 2, 3, 12) and asked == [(2, 1), (0, 1), (2, 2), (0, 2)]
    assert not confirmed(refit({1: {0: 20, 2: 40}, 2: {0: 39, 2: 39}}), 2, 3, 12)  # a draw: no evidence
    assert not confirmed(refit({1: {0: 2, 2: 11}}), 2, 3, 12)  # too few in one fit
    assert confirmed(refit({}), 2, 1, 12)  # fits 1: the first fit decides alone
    assert not confirmed(refit(steady), 2, 3, 12, ratio=1.8)  # 38 is not more than 1.8 x 22
    assert confirmed(refit(steady), 2, 3, 12, ratio=1.7)
    asked.clear()
    assert confirmed(refit({6: {0: 1, 2: 30}, 7: {0: 1, 2: 30}}), 2, 3, 12, seed=5) and asked[0] == (2, 6)


def test_a_fit_under_another_seed_draws_other_samples_of_the_same_matches(city_index, city):
    with Index.load(city_index) as index:
        query, same, _ = _city_features(index, city)
        other = index.xfeat_features(same)
        counts = [xfeat_inliers(query, other, seed) for seed in range(4)]
        assert (
            counts[0] == xfeat_inliers(query, other) and min(counts) >= 12
        )  # a true pair holds in every draw
        assert max(counts) - min(counts) <= 0.2 * max(counts)


def test_the_displacement_evidence_counts_the_matches_that_move_together_in_any_order():
    """consistent_mask: the matches within window / 2 (x and y) of the displacement most of them share;
    a permutation of the matches permutes the mask and nothing else (no sampling, no seed)."""
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 640, (300, 2))
    b = rng.uniform(0, 640, (300, 2))  # 300 unrelated matches ...
    b[:120] = a[:120] + [40.0, -12.0] + rng.uniform(-7.9, 7.9, (120, 2))  # ... of which 120 move together
    b[120] = a[120] + [40.0 + 16.5, -12.0]  # just outside a 16-px box around the shift, from its centre
    matches = np.stack([np.arange(300)] * 2, axis=1)
    mask = consistent_mask(a, b, matches, 32.0)
    assert mask[:120].all() and mask.sum() <= 125  # a few of the unrelated may fall in the box by chance
    for seed in range(5):
        p = np.random.default_rng(seed).permutation(300)
        assert np.array_equal(consistent_mask(a, b, matches[p], 32.0), mask[p])
    assert consistent_mask(a, b, matches[:0], 32.0).shape == (0,)
    # two equal clusters: the one chosen does not follow the input order either
    c = a.copy()
    c[:50], c[50:100] = a[:50] + 100, a[50:100] - 100
    tied = np.stack([np.arange(100)] * 2, axis=1)
    first = consistent_mask(a, c, tied, 8.0)
    assert first.sum() == 50 and np.array_equal(consistent_mask(a, c, tied[::-1], 8.0), first[::-1])


def _all_pairs_consistent_mask(kpts0, kpts1, matches, window_px):
    """consistent_mask's definition, every pair of matches compared (what it computed before it tested
    only the pairs within the window in x)."""
    out = np.zeros(len(matches), bool)
    d = kpts1[matches[:, 1]].astype(np.float64) - kpts0[matches[:, 0]].astype(np.float64)
    order = np.lexsort((d[:, 1], d[:, 0]))
    near = (np.abs(d[order, None, :] - d[None, order, :]) <= window_px / 2).all(2)
    out[order] = near[int(np.argmax(near.sum(1)))]
    return out


@pytest.mark.parametrize("grid", ["integer", "float"])
def test_the_displacement_evidence_is_its_all_pairs_definition(grid):
    """Matches exactly on the window's edge, equal displacements, one match, a window of 0 or wider than
    the image: the same mask as comparing every pair."""
    rng = np.random.default_rng(11)
    for case in range(150):
        n0, n1 = rng.integers(1, 200, 2)
        if grid == "integer":  # XFeat's keypoints: whole pixels, so many displacements sit on the edge
            a, b = (rng.integers(0, 24, (n, 2)).astype(np.float32) for n in (n0, n1))
        else:
            a, b = (rng.uniform(0, 60, (n, 2)).astype(np.float32) for n in (n0, n1))
        matches = np.stack([rng.integers(0, n0, 300), rng.integers(0, n1, 300)], 1)[: rng.integers(1, 300)]
        for window in (0.0, 1.0, 2.0, 7.5, 32.0, 1e6):
            want = _all_pairs_consistent_mask(a, b, matches, window)
            assert np.array_equal(consistent_mask(a, b, matches, window), want), (case, window)


def test_the_displacement_evidence_tells_the_same_place_from_another_whatever_the_order(city_index, city):
    with Index.load(city_index) as index:
        query, same, far = _city_features(index, city)
        count = evidence_count(default_conf["tiebreak"], index.xfeat.options["long_side"])
        right, wrong = count(query, index.xfeat_features(same)), count(query, index.xfeat_features(far))
        assert right >= 12 and right > 2 * wrong
        kq, dq = query
        p = np.random.default_rng(1).permutation(len(kq))
        assert count((kq[p], dq[p]), index.xfeat_features(same)) == right  # the query's keypoints reordered
        matches, counted = evidence_matches(
            query, index.xfeat_features(same), default_conf["tiebreak"], index.xfeat.options["long_side"]
        )
        assert counted.sum() == right and len(matches) == len(counted)
        # evidence `ransac` (the rule before) is RANSAC's inliers, which fits re-asks
        assert evidence_count({**default_conf["tiebreak"], "evidence": "ransac"}, 640) is None


def _city_features(index, city):
    """(XFeat features of a query, position of its place's database image, of a place far from it)."""
    q = load_dataset(city).queries[0]
    pano = q.path.name.split("@")[7]  # the benchmark name's place id
    names = [r["name"] for r in index.rows(list(range(index.num_base)))]
    same = next(p for p, n in enumerate(names) if n.split("@")[7] == pano)
    return index.xfeat.extractor()(read_image(q.path)), same, len(names) - 1


def test_index_stores_xfeat_features_and_its_model(city_index):
    with Index.load(city_index) as index:
        assert index.xfeat is not None and len(index.xfeat) == index.num_base
        kpts, desc = index.xfeat_features(0)
        assert desc.dtype == np.int8 and desc.shape[1] == 64 and 100 <= len(kpts) <= 1024
        assert kpts.min() >= 0 and kpts.max() < 640  # in the 640-px working image
        files = index.manifest["files"]
        assert "xfeat/model.onnx" in files and "xfeat/desc.npy" in files
        assert json.loads((index.dir / "xfeat" / "extractor.json").read_text()) == {
            "long_side": 640,
            "max_keypoints": 1024,
        }


@pytest.mark.parametrize("evidence", ["displacement", "ransac"])
def test_geometry_promotes_a_near_tie_but_never_a_clearly_worse_candidate(city_index, city, evidence):
    with Index.load(city_index) as index:
        query, same, other = _city_features(index, city)
        positions = np.array([other, same])
        count = evidence_count({**default_conf["tiebreak"], "evidence": evidence}, 640)
        res = tie_break(
            lambda: query, positions, np.array([0.90, 0.899]), 0.01, index.xfeat_features, count=count
        )
        assert res.moved == 1
        assert res.inliers[same] >= 12 and res.inliers[same] > 2 * res.inliers[other]
        far = tie_break(
            lambda: query, positions, np.array([0.90, 0.85]), 0.01, index.xfeat_features, count=count
        )
        assert far.moved is None and far.inliers == {}  # beyond the margin: not even matched


def test_additions_carry_xfeat_features_through_compaction(index_copy, city):
    path = load_dataset(city).queries[0].path
    with Index.load(index_copy) as index:
        added = additions.prepare(index, path.read_bytes(), path.name, path.name, latlon=(55.8, 13.3))
        new = index.add_prepared(added)
        kpts, desc = index.xfeat_features(index.pos_of(new))
        assert len(kpts) > 100 and np.array_equal(desc, added.features.xfeat[1])
        calibration = index.calibration
    compact(index_copy)
    with Index.load(index_copy) as index:
        assert index.num_added == 0
        assert calibration is not None and index.calibration == calibration  # re-ranking's null travels too
        kpts2, desc2 = index.xfeat_features(index.pos_of(new))
        assert np.array_equal(kpts2, kpts) and np.array_equal(desc2, desc)


def test_without_the_learned_descriptor_there_is_no_tie_break(classic_index):
    from vpr.cli import build_parser
    from vpr.cli.index import overrides

    with Index.load(classic_index) as index:  # --no-cnn: no near-ties to break
        assert index.xfeat is None and not (index.dir / "xfeat").exists()
    args = build_parser().parse_args(["index", "db", "--out", "idx", "--no-xfeat"])
    assert overrides(args)["xfeat"] == {"enabled": False}


@pytest.mark.parametrize(
    "bad",
    [{"margin_sigma": -1}, {"candidates": 1}, {"enabled": "yes"}, {"evidence": "hough"}, {"window": 0}],
)
def test_bad_tiebreak_options_are_refused_by_name(bad):
    from vpr import config, options
    from vpr.errors import ConfigError

    with pytest.raises(ConfigError, match=r"query\.tiebreak"):
        config.resolve("default", {"query": {"tiebreak": bad}})
    with pytest.raises(ConfigError, match=r"query\.tiebreak"):
        options.resolve({"tiebreak": bad})


def test_break_ties_as_a_whole_reads_the_spread_without_the_prior_and_keeps_to_the_budget(city_index, city):
    from vpr.rerank import PairCache, matches_of
    from vpr.tiebreak import learned_spread

    with Index.load(city_index) as index:
        r = Retriever(index)
        qf, _ = r.encode(read_image(load_dataset(city).queries[5].path))
        plain = r.shortlist(qf, "fused", 50)
        assert plain.learned_spread == pytest.approx(learned_spread(index, qf.learned))
        row = index.row(int(plain.positions[0]))
        prior = r.shortlist(qf, "fused", 50, prior=(row["lat"], row["lon"], 30.0))
        assert prior.learned_spread is None  # prior-filtered similarities never scale the margin
        # a budget already spent: nothing is matched and the order stands
        matches = matches_of(index, plain.positions, plain.scores)
        before = [m.pos for m in matches]
        cache = PairCache()
        ms = break_ties(index, qf, matches, r.options.tiebreak, cache, plain.learned_spread, 0.0)
        assert ms == 0.0 and [m.pos for m in matches] == before and cache.query_xfeat is None
        # with time: the near-ties (a margin wide enough to make some) are matched once, then cached
        wide = {**r.options.tiebreak, "margin_sigma": 50.0}
        break_ties(index, qf, matches, wide, cache, plain.learned_spread)
        assert cache.query_xfeat is not None and len(cache.xfeat_inliers) >= 2
        assert all(m.xfeat_inliers is not None for m in matches[: wide["candidates"]])


def test_xfeat_mutual_matches_equal_a_brute_force_reference():
    from vpr.features.xfeat import mutual_matches

    rng = np.random.default_rng(5)
    a = rng.integers(-100, 100, (300, 64)).astype(np.int8)
    b = np.concatenate([a[:120] + rng.integers(-3, 3, (120, 64)), rng.integers(-100, 100, (200, 64))]).astype(
        np.int8
    )
    sim = a.astype(np.float32) @ b.astype(np.float32).T
    expected = [
        (i, int(sim[i].argmax())) for i in range(len(a)) if int(sim[:, sim[i].argmax()].argmax()) == i
    ]
    assert [tuple(m) for m in mutual_matches(a, b).tolist()] == expected and len(expected) >= 120


@pytest.mark.parametrize("dim", [64, 300])
def test_xfeat_mutual_matches_keep_the_first_of_equal_similarities(dim):
    """Rows repeated on both sides and products at the int8 extremes: each row's best column and each
    column's best row are the first of equals, as float argmax gives them, with XFeat's 64 dimensions
    (one product) and with descriptors too long for that (a second product for the way back)."""
    from vpr.features.xfeat import mutual_matches

    rng = np.random.default_rng(dim)
    for case in range(60):
        lo, hi = [(-2, 3), (-128, 128), (-128, -127), (127, 128)][case % 4]
        a = rng.integers(lo, hi, (int(rng.integers(1, 1025 if case % 10 == 0 else 300)), dim)).astype(np.int8)
        b = rng.integers(lo, hi, (int(rng.integers(1, 300)), dim)).astype(np.int8)
        a[: len(a) // 2] = a[0]
        sim = a.astype(np.float64) @ b.astype(np.float64).T
        back = sim.argmax(0)
        expected = [(i, int(j)) for i, j in enumerate(sim.argmax(1)) if back[j] == i]
        assert [tuple(m) for m in mutual_matches(a, b).tolist()] == expected, case


def test_the_query_xfeat_started_beside_verification_changes_nothing_but_when(city_index, city):
    """With near-ties in the retrieval order, the query's XFeat starts before verification (overlap): the
    answer is the one the sequential order gives, and no extraction outlives the query, decisive or not."""
    from vpr.rerank import PairCache

    with Index.load(city_index) as index:
        r = Retriever(index)
        for q in load_dataset(city).queries[:3]:
            qf, _ = r.encode(read_image(q.path))
            found = r.shortlist(qf, "fused", 50)
            answers = []
            for overlap in (True, False):
                # a margin wide enough that the first candidates are near-ties; the decisive rule off
                # (a ratio no verification reaches) so the tie-break itself runs, then on
                for ratio in (100.0, 1.5):
                    cache = PairCache()
                    opts = {"decisive_ratio": ratio, "tiebreak": {"margin_sigma": 50.0, "overlap": overlap}}
                    done = r.rerank(qf, found, 50, cache, options=opts)
                    assert cache.pending_xfeat is None
                    # started ahead, the query's XFeat is extracted even when verification decides
                    assert (cache.query_xfeat is not None) == (overlap or ratio == 100.0)
                    answers.append([(m.pos, m.inliers, m.xfeat_inliers) for m in done.matches[:5]])
            assert answers[:2] == answers[2:]
            assert any(x is not None for _, _, x in answers[0])  # the tie-break ran and matched


def test_a_database_of_small_frames_is_not_upsampled_past_max_upsample(tmp_path, caplog, city_index):
    import cv2

    from vpr.datasets.base import GeoImage
    from vpr.features.xfeat import XFeatExtractor
    from vpr.index.models import xfeat_side

    def images(w, h, n=20):
        out = []
        for i in range(n):
            p = tmp_path / f"{w}x{h}_{i}.png"
            cv2.imwrite(str(p), np.full((h, w), i * 10, np.uint8))
            out.append(GeoImage(p))
        return out

    small = images(64, 32)
    with caplog.at_level("INFO", logger="vpr"):
        assert xfeat_side(small, 640, 5.0) == 320  # Nordland's 64x32 frames: 5x, not 10x
    assert "XFeat at 320 px (database images 64 px: at most 5x upsampled, not 640)" in caplog.text
    assert xfeat_side(small, 640, 20.0) == 640  # the cap above the asked side: the asked side
    assert xfeat_side(images(960, 540), 640, 5.0) == 640  # photos are only ever downsampled
    unreadable = [GeoImage(tmp_path / "missing.png")] + small[:3]
    assert xfeat_side(unreadable, 640, 5.0) == 320  # a missing file is left to the extraction's report
    assert xfeat_side([GeoImage(tmp_path / "missing.png")], 640, 5.0) == 640
    # the side recorded is the one queries are resized to: a 64x32 frame is seen at 320x160
    with Index.load(city_index) as index:
        model = index.xfeat.folder / "model.onnx"
    frame = np.random.default_rng(0).integers(0, 255, (32, 64), np.uint8)
    kpts, _ = XFeatExtractor(model, long_side=320)(frame)
    assert len(kpts) and kpts[:, 0].max() < 320 and kpts[:, 1].max() < 160


def _scene():
    """A query of 90 XFeat points and two near-tie candidates (issue 55 item 4): the top-1's 60 matches
    scatter over a 100-px box of displacements (another place seen through chance matches), the
    second's 30 matches all move by one displacement (the same place, shifted)."""
    rng = np.random.default_rng(5)
    q = rng.uniform(0, 640, (90, 2)).astype(np.float32)
    desc = rng.integers(-127, 128, (90, 64)).astype(np.int8)
    scattered = (q[:60] + rng.uniform(-50, 50, (60, 2))).astype(np.float32)
    shifted = (q[60:] + np.float32([37.0, -12.0])).astype(np.float32)
    return (q, desc), {0: (scattered, desc[:60]), 1: (shifted, desc[60:])}


def _decide(tiebreak: dict, sims=(0.80, 0.77), sigma=0.02):
    query, cands = _scene()
    t = tiebreak
    return tie_break(
        lambda: query,
        np.array([0, 1]),
        np.array(sims),
        sigma,
        cands.__getitem__,
        t["margin_sigma"],
        t["min_inliers"],
        fits=t["fits"],
        ratio=t["ratio"],
        count=evidence_count(t, 640),
    ).moved


def test_the_default_window_and_margin_decide_a_near_tie_that_x4_or_a_half_would_not():
    """The default tie-break promotes the candidate whose matches agree on one displacement over the
    top-1 whose matches scatter: its window (0.05 of the side: 32 px) sees 30 against a few; a window
    x4 (128 px) gathers most of the scattered ones and keeps the order. The second is 1.5 sigma behind:
    a near-tie under the default margin (2 sigma), not under half of it."""
    t = default_conf["tiebreak"]
    assert _decide(t) == 1
    assert _decide({**t, "window": 4 * t["window"]}) is None
    assert _decide({**t, "margin_sigma": t["margin_sigma"] / 2}) is None
    query, cands = _scene()
    count = evidence_count(t, 640)
    assert count(query, cands[1]) == 30 and count(query, cands[0]) < 30 / t["ratio"]
