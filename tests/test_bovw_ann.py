"""Approximations against exact references: the inverted file vs a sparse dot product, ANN vs exact."""

import numpy as np
import pytest
import scipy.sparse as sp

from vpr import ann
from vpr.bovw import InvertedFile
from vpr.errors import ConfigError
from vpr.vlad import PCAWhitening, l2n, vlad
from vpr.vocab import TreeVocabulary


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
    s, i = ivf.search(words[3], 5)
    assert i[0] == 3 and np.all(np.diff(s) <= 0)


def test_stop_words_are_removed():
    words = [np.array([0, 1, 2]), np.array([0, 3]), np.array([0, 4])]
    ivf = InvertedFile.build(words, 5, stop_fraction=0.2)
    assert ivf.idf[0] == 0 and ivf.ptr[1] - ivf.ptr[0] == 0


def _low_rank(n, rng, d=64, rank=8):
    """Unit vectors near a low-dimensional subspace, like real global descriptors."""
    basis = np.random.default_rng(99).normal(size=(rank, d))
    return l2n(rng.normal(size=(n, rank)) @ basis + 0.05 * rng.normal(size=(n, d))).astype(np.float32)


def test_ivfpq_agrees_with_exact_search():
    rng = np.random.default_rng(0)
    xb, xq = _low_rank(10_000, rng), _low_rank(200, rng)
    index = ann.build(xb, "IVF64,PQ16", nprobe=16)
    _, Iref = ann.exact_search(xb, xq, 10)
    _, Iann = ann.search_refined(index, xb, xq, 10)
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(Iref, Iann)])
    assert recall >= 0.95, recall
    _, Iraw = ann.search(index, xq, 10)  # without refinement the PQ codes alone lose some
    assert np.mean([len(set(a) & set(b)) / 10 for a, b in zip(Iref, Iraw)]) <= recall


def test_auto_factory_and_bad_factory():
    assert ann.resolve_factory("auto", 1000, 256) == "Flat"
    assert ann.resolve_factory("auto", 1_000_000, 256) == "IVF4096,PQ64"
    with pytest.raises(ConfigError, match="invalid faiss factory"):
        ann.build(np.ones((10, 8), np.float32), "IVFnonsense")


def test_vlad_properties_and_whitening():
    rng = np.random.default_rng(2)
    centroids = rng.random((8, 16)).astype(np.float32)
    v = vlad(rng.random((100, 16)).astype(np.float32), centroids)
    assert v.shape == (128,) and np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    assert not vlad(np.zeros((0, 16), np.float32), centroids).any()
    x = rng.normal(size=(50, 128)).astype(np.float32)
    pca = PCAWhitening.fit(x, 256)
    assert pca.dim == 49 and pca(x).shape == (50, 49)


def test_randomized_pca_whitens_like_the_exact_one(monkeypatch):
    rng = np.random.default_rng(4)
    # VLAD-like: a decaying spectrum in 3000 dimensions
    x = (rng.normal(size=(2500, 300)) * np.linspace(3, 0.2, 300)) @ rng.normal(size=(300, 3000))
    x = l2n(x.astype(np.float32) + 0.01 * rng.normal(size=x.shape).astype(np.float32), axis=1)
    exact = PCAWhitening.fit(x, 64)
    monkeypatch.setattr("vpr.vlad.EXACT_MAX", 1000)
    fast = PCAWhitening.fit(x, 64)
    a, b = exact(x[:200]), fast(x[:200])
    # axes may flip sign: compare the whitened vectors' similarity structure
    np.testing.assert_allclose(a @ a.T, b @ b.T, atol=0.02)


def test_tree_vocabulary_assigns_like_brute_force_within_a_cluster():
    rng = np.random.default_rng(3)
    x = rng.random((5000, 32)).astype(np.float32)
    voc = TreeVocabulary.train(x, 8, 16)
    w = voc.assign(x[:200])
    assert voc.size == 128 and w.min() >= 0 and w.max() < 128
    top = w // 16
    leaves = voc.leaves[top]  # [200, 16, 32]
    brute = np.argmin(((leaves - x[:200, None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(w % 16, brute)
