"""vpr.vlad: VLAD and PCA-whitening."""

import numpy as np
import pytest

from vpr.vlad import PCAWhitening, l2n, vlad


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


@pytest.mark.parametrize("n", [30, 200])  # the Gram trick (fewer samples than dimensions) and the direct one
def test_pca_axes_have_their_largest_component_positive_so_a_build_does_not_depend_on_lapack(n):
    x = np.random.default_rng(3).standard_normal((n, 64)) * np.linspace(3, 0.5, 64)
    pca = PCAWhitening.fit(x, 16)
    rows = np.abs(pca.proj).argmax(1)
    assert (pca.proj[np.arange(16), rows] > 0).all()
    # -x has the same axes, up to their signs (the Gram trick's come out negated): the same projection
    np.testing.assert_allclose(PCAWhitening.fit(-x, 16).proj, pca.proj, atol=1e-5)


def test_vlad_equals_a_brute_force_residual_reference():
    """An oracle written from the definition (Jegou et al. 2010; intra-normalisation, Arandjelovic and
    Zisserman 2013): per centroid the sum of x - c over the descriptors nearest to it, each block
    L2-normalised, signed square root, then L2 over the whole. Plain per-cluster sums fail it."""
    rng = np.random.default_rng(5)
    c = rng.random((6, 8)).astype(np.float32)
    x = rng.random((300, 8)).astype(np.float32)
    nearest = np.argmin(((x[:, None] - c[None]) ** 2).sum(-1), 1)
    blocks = np.zeros((6, 8))
    for i, k in enumerate(nearest):
        blocks[k] += x[i] - c[k]
    for k in range(6):
        n = np.linalg.norm(blocks[k])
        blocks[k] = blocks[k] / n if n > 0 else 0
    v = np.sign(blocks) * np.sqrt(np.abs(blocks))
    ref = (v / np.linalg.norm(v)).ravel()
    np.testing.assert_allclose(vlad(x, c), ref, atol=1e-5)


@pytest.mark.parametrize("eps", [0.0, 0.05])
@pytest.mark.parametrize("n", [40, 400])  # fewer samples than dimensions (the Gram trick), and more
def test_pca_whitening_equals_an_independent_eigh_reference(eps, n):
    """Issue 55 item 4: removing the whitening (plain PCA) or not subtracting the mean passed the suite.
    The oracle: numpy's covariance and eigh, written from the definition (Jegou & Chum 2012), on data whose
    mean is far from 0 and whose axes have very different spreads; compared through the whitened vectors'
    cosines (axis signs are arbitrary). And the whitened training data has zero mean and, without eps,
    unit variance along every kept axis."""
    rng = np.random.default_rng(7)
    d, dim = 60, 12
    x = (rng.standard_normal((n, d)) * np.geomspace(8, 0.1, d)) @ np.linalg.qr(rng.standard_normal((d, d)))[0]
    x = (x + 3.0).astype(np.float32)
    pca = PCAWhitening.fit(x, dim, eps_fraction=eps)
    mu = x.astype(np.float64).mean(0)
    evals, evecs = np.linalg.eigh(np.cov(x - mu, rowvar=False))
    top = np.argsort(evals)[::-1][: min(dim, n - 1)]
    lam = evals[top]
    ref = l2n(((x - mu) @ evecs[:, top]) / np.sqrt(lam + eps * lam.mean()))
    got = pca(x)
    np.testing.assert_allclose(got @ got.T, ref @ ref.T, atol=2e-4)
    z = (x - pca.mean).astype(np.float64) @ pca.proj.T.astype(np.float64)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-3)
    if eps == 0:
        np.testing.assert_allclose(z.var(0, ddof=1), 1, rtol=1e-3)
