"""vpr.ann: faiss factories against exact search."""

import numpy as np
import pytest

from vpr import ann
from vpr.errors import ConfigError
from vpr.vlad import l2n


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
    assert ann.resolve_factory("auto", 1_000_000, 256) == "IVF4096,PQ64x4fs"
    assert ann.resolve_factory("auto", 100_000, 1920) == "IVF1024,PQ64x4fs"
    assert ann.resolve_factory("auto", 100_000, 100) == "IVF1024,PQ50x4fs"  # an even divisor of d
    with pytest.raises(ConfigError, match="invalid faiss factory"):
        ann.build(np.ones((10, 8), np.float32), "IVFnonsense")


def test_auto_factory_for_any_dimension():
    from vpr.ann import resolve_factory

    assert resolve_factory("auto", 100_000, 256) == "IVF1024,PQ64x4fs"
    assert resolve_factory("auto", 100_000, 99) == "IVF1024,PQ33x4fs"  # odd: was a StopIteration
    assert resolve_factory("auto", 100_000, 97) == "IVF1024,Flat"  # prime: no useful split
    x = np.random.default_rng(0).standard_normal((60_000, 99)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    index = ann.build(x, "auto")
    assert index.ntotal == 60_000


def test_the_learned_descriptor_has_its_own_faiss_options(tmp_path):
    """Above 50,000 images `auto` gives the learned kind one 4-bit sub-quantizer per 8 dimensions (at
    100k its exact top-1 came back for 0.97 of the queries, against 0.83 with VLAD's 64), and each kind
    reads its own section (a factory given for learned does not change VLAD's)."""
    from vpr import config
    from vpr.backends.faiss_backend import FaissBackend

    assert ann.resolve_factory("auto", 100_000, 1920, 1920 // 8) == "IVF1024,PQ240x4fs"
    rng = np.random.default_rng(0)
    vectors = {
        k: l2n(rng.standard_normal((300, d)).astype(np.float32), axis=1)
        for k, d in (("vlad", 32), ("learned", 48))
    }
    conf = config.resolve("default", {"learned": {"factory": "IVF4,Flat", "nprobe": 2}})
    for kind in vectors:
        (tmp_path / ("netvlad" if kind == "learned" else kind)).mkdir()
    FaissBackend.create(conf, tmp_path, tmp_path, None, None, vectors, None)
    import faiss

    learned = faiss.read_index(str(tmp_path / "netvlad" / "ann.faiss"))
    vlad_index = faiss.read_index(str(tmp_path / "vlad" / "ann.faiss"))
    assert faiss.extract_index_ivf(learned).nlist == 4 and faiss.extract_index_ivf(learned).nprobe == 2
    assert isinstance(vlad_index, faiss.IndexFlat)  # VLAD keeps its own `auto`: exact at 300 images


def test_an_older_manifest_reads_its_learned_faiss_options_from_vlad_s():
    from vpr import config

    old = {k: v for k, v in config.DEFAULT.items()}
    old = {
        **old,
        "learned": {"enabled": True, "colour": True},
        "vlad": {**old["vlad"], "factory": "IVF64,Flat", "nprobe": 8},
    }
    up = config.upgrade(old)["learned"]
    assert up == {"enabled": True, "kinds": ["learned"], "colour": True, "factory": "IVF64,Flat", "nprobe": 8}
