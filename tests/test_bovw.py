"""vpr.bovw: the inverted file against a sparse tf-idf product."""

import numpy as np
import pytest
import scipy.sparse as sp

from vpr import search
from vpr.bovw import InvertedFile
from vpr.grow import SparseRows


def _tfidf_matrix(words, vocab, sqrt_tf, idf):
    rows, cols, vals = [], [], []
    for i, w in enumerate(words):
        u, c = np.unique(w, return_counts=True)
        rows += [i] * len(u)
        cols += u.tolist()
        vals += ((np.sqrt(c) if sqrt_tf else c) * idf[u]).tolist()
    m = sp.csr_matrix((vals, (rows, cols)), shape=(len(words), vocab))
    norms = np.sqrt(np.asarray(m.multiply(m).sum(1)).ravel())
    return sp.diags(1 / np.where(norms > 0, norms, 1)) @ m


@pytest.mark.parametrize("sqrt_tf, stop", [(False, 0.0), (True, 0.0), (True, 0.05)])
def test_inverted_file_equals_sparse_dot_product(sqrt_tf, stop):
    rng = np.random.default_rng(1)
    vocab = 500
    words = [rng.zipf(1.3, rng.integers(0, 300)) % vocab for _ in range(60)]
    ivf = InvertedFile.build(words, vocab, sqrt_tf, stop)
    db = _tfidf_matrix(words, vocab, sqrt_tf, ivf.idf)
    for q in words[:5] + [rng.integers(0, vocab, 200), np.zeros(0, np.int64)]:
        qv = _tfidf_matrix([q], vocab, sqrt_tf, ivf.idf)
        ref = np.asarray((db @ qv.T).todense()).ravel()
        np.testing.assert_allclose(ivf.scores(q), ref, rtol=1e-5, atol=1e-6)
    assert ivf.ids.dtype == np.int32 and ivf.tf.dtype == np.uint8
    none = SparseRows(len(ivf.idf))
    s, i = search.top_k(search.bovw_scores(ivf, none, np.ones(60, bool), words[3]), np.arange(60), 5)
    assert i[0] == 3 and np.all(np.diff(s) <= 0)


def test_stop_words_are_removed():
    words = [np.array([0, 1, 2]), np.array([0, 3]), np.array([0, 4])]
    ivf = InvertedFile.build(words, 5, stop_fraction=0.2)
    assert ivf.idf[0] == 0 and ivf.ptr[1] - ivf.ptr[0] == 0


def test_max_postings_leaves_out_the_query_words_of_longer_lists_only():
    rng = np.random.default_rng(4)
    vocab = 300
    words = [rng.zipf(1.3, rng.integers(20, 200)) % vocab for _ in range(80)]
    ivf = InvertedFile.build(words, vocab, sqrt_tf=True)
    lengths = np.diff(ivf.ptr)
    q = words[7]
    qw, qv = ivf.query_vector(q)
    cap = int(np.percentile(lengths[qw], 60))
    kw, kv = ivf.query_vector(q, cap)
    assert 0 < len(kw) < len(qw) and set(kw.tolist()) == {w for w in qw.tolist() if lengths[w] <= cap}
    np.testing.assert_array_equal(kv, qv[np.isin(qw, kw)])  # weights of the full query vector, kept
    # the walk is the product of what is kept: the database's tf-idf rows against the kept weights
    db = _tfidf_matrix(words, vocab, True, ivf.idf)
    dense = np.zeros(vocab)
    dense[kw] = kv
    np.testing.assert_allclose(ivf.scores(q, cap), db @ dense, rtol=1e-5, atol=1e-6)
    assert np.array_equal(ivf.scores(q, 0), ivf.scores(q)) and not np.allclose(
        ivf.scores(q, cap), ivf.scores(q)
    )
    live = [ivf.query_vector(words[3])]  # an addition scores against the same kept words
    s = search.bovw_scores(ivf, SparseRows.of(live, vocab), np.ones(81, bool), q, cap)
    np.testing.assert_allclose(s[80], dense[live[0][0]] @ live[0][1], rtol=1e-5)


def test_idf_is_log_n_over_df_computed_by_hand():
    """An oracle independent of the code under test: 4 images, df by counting (a wrong idf, e.g. 1, fails)."""
    words = [np.array([0, 1, 1]), np.array([0, 2]), np.array([0, 1]), np.array([3, 3, 3])]
    ivf = InvertedFile.build(words, 5, sqrt_tf=False)
    np.testing.assert_allclose(
        ivf.idf, [np.log(4 / 3), np.log(4 / 2), np.log(4 / 1), np.log(4 / 1), 0.0], rtol=1e-6
    )
    # image 0 as a query against image 2, by hand: tf-idf vectors (word 0: 1 x log 4/3, word 1: 2 x log 2)
    a = np.array([np.log(4 / 3), 2 * np.log(2), 0, 0])
    b = np.array([np.log(4 / 3), np.log(2), 0, 0])
    expected = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    assert ivf.scores(words[0])[2] == pytest.approx(expected, rel=1e-5)
    assert ivf.scores(words[0])[3] == 0  # no shared word


def test_stop_words_are_the_most_frequent_words_by_a_brute_force_count():
    """Issue 55 item 4: the stop words reversed (the rarest dropped) passed the suite. Word w is in
    exactly w + 1 of 40 images (so every document frequency differs): the top quarter of the words
    used, by a count written here, are the ones dropped, and every other word keeps log(N / df)."""
    vocab, n = 40, 40
    words = [
        np.array([w for w in range(vocab) if i <= w] + [vocab - 1] * (i % 3), np.int64) for i in range(n)
    ]
    df = np.array([sum(w in set(im.tolist()) for im in words) for w in range(vocab)])
    assert sorted(df.tolist()) == list(range(1, 41))
    ivf = InvertedFile.build(words, vocab, stop_fraction=0.25)
    commonest = sorted(range(vocab), key=lambda w: -df[w])[:10]
    assert set(np.flatnonzero(ivf.idf == 0).tolist()) == set(commonest)
    kept = [w for w in range(vocab) if w not in commonest]
    np.testing.assert_allclose(ivf.idf[kept], np.log(n / df[kept]), rtol=1e-6)
    assert all(ivf.ptr[w + 1] == ivf.ptr[w] for w in commonest)  # no postings for a stop word
