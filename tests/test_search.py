"""vpr.search: the search primitives against brute force."""

import numpy as np

from vpr import geo, search
from vpr.bovw import InvertedFile, tfidf_vector
from vpr.grow import SparseRows


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_top_k_is_best_first_with_ties_by_the_lower_position():
    s, p = search.top_k(np.array([0.5, 0.9, 0.5, 0.1], np.float32), np.array([7, 3, 2, 9]), 3)
    assert p.tolist() == [3, 2, 7] and s.tolist() == [np.float32(0.9), np.float32(0.5), np.float32(0.5)]


def test_top_k_of_many_scores_equals_the_full_sort_ties_and_nan_included():
    rng = np.random.default_rng(3)
    for n, k in [(10, 3), (1000, 1), (1000, 10), (100_000, 100), (5000, 2000)]:
        scores = np.round(rng.random(n), 2).astype(np.float32)  # many ties at the k-th score
        scores[:: max(1, n // 50)] = np.nan if n == 1000 else scores[0]
        pos = rng.permutation(n)
        order = np.lexsort((pos, -scores))[:k]  # the definition
        got = search.top_k(scores, pos, k)
        assert np.array_equal(got[1], pos[order]), (n, k)
        np.testing.assert_array_equal(got[0], scores[order])


def test_within_is_a_haversine_radius_over_the_live_images():
    latlon = np.array([[55.0, 13.0], [55.0, 13.001], [55.0, 13.01], [np.nan, np.nan], [55.0, 13.0005]])
    alive = np.array([True, True, True, True, False])
    prior = (55.0, 13.0, 100.0)  # 13.001 is ~64 m east, 13.01 ~640 m
    d = geo.haversine_m(55.0, 13.0, latlon[:, 0], latlon[:, 1])
    expected = [i for i in range(5) if alive[i] and np.isfinite(d[i]) and d[i] <= 100.0]
    assert search.within(latlon, alive, prior).tolist() == expected == [0, 1]


def test_scan_and_merge_live_equal_a_brute_force_search():
    rng = np.random.default_rng(0)
    base, live = _unit(rng.normal(size=(30, 8))), _unit(rng.normal(size=(5, 8)))
    alive = np.ones(35, bool)
    alive[[3, 31]] = False  # removed: one of the version's, one addition
    v = _unit(rng.normal(size=(1, 8)))[0]
    every = np.concatenate([base, live]) @ v
    ok = np.nonzero(alive)[0]
    brute = ok[np.argsort(-every[ok], kind="stable")][:6]
    allowed = np.arange(35)
    assert search.scan(base, live, alive, v, 6, allowed)[1].tolist() == brute.tolist()
    some = np.array([1, 3, 5, 30, 31, 34])
    ref = [p for p in some[np.argsort(-every[some], kind="stable")] if alive[p]][:4]
    assert search.scan(base, live, alive, v, 4, some)[1].tolist() == ref
    # a version search that returned -1 padding and a removed image, merged with the live scan
    version = np.argsort(-(base @ v), kind="stable")[:8]
    scores = np.concatenate([(base @ v)[version], [-np.inf]]).astype(np.float32)
    pos = np.concatenate([version, [-1]])
    merged = search.merge_live(scores, pos, live, alive, v, 6)[1]
    assert merged.tolist() == brute.tolist()


def test_bovw_scores_of_live_additions_equal_the_inverted_file_of_them():
    rng = np.random.default_rng(1)
    words = [rng.integers(0, 50, rng.integers(5, 40)) for _ in range(12)]
    ivf = InvertedFile.build(words[:8], 50)
    live = [tfidf_vector(w, np.asarray(ivf.idf), ivf.sqrt_tf) for w in words[8:]]
    alive = np.ones(12, bool)
    alive[9] = False
    q = words[10]
    s = search.bovw_scores(ivf, SparseRows.of(live, 50), alive, q)
    qw, qv = ivf.query_vector(q)
    dense_q = np.zeros(50)
    dense_q[qw] = qv
    for j, (lw, lv) in enumerate(live):
        if j != 1:  # addition 9 is removed
            dense = np.zeros(50)
            dense[lw] = lv
            assert abs(s[8 + j] - dense @ dense_q) < 1e-6
    np.testing.assert_allclose(s[:8], ivf.scores(q), rtol=1e-6)
    assert s[9] == 0 and s[10] > 0.99  # removed scores 0; the query itself scores 1


def test_the_exact_reference_is_built_once_for_concurrent_queries(city_index, monkeypatch):
    """vpr.index.searcher: the brute-force reference is made on first use; readers arriving together
    (the service's queries hold the lock to read, concurrently) build it once and get the same answer."""
    import threading

    from vpr import ann
    from vpr.index import Index

    built, real = [], ann.build
    monkeypatch.setattr(ann, "build", lambda *a, **k: built.append(1) or real(*a, **k))
    with Index.load(city_index) as index:
        v = np.asarray(index.view.vectors["vlad"][5])
        out = []
        threads = [
            threading.Thread(target=lambda: out.append(index.global_search("vlad", v, 3, "exact")))
            for _ in range(4)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
        assert len(out) == 4 and len(built) == 1
        assert all(pos.tolist() == out[0][1].tolist() for _, pos in out) and out[0][1][0] == 5
