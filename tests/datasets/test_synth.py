"""vpr.datasets.synth: the synthetic city."""

import hashlib

import numpy as np

from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig, main
from vpr.features import get_extractor
from vpr.images import read_gray
from vpr.verify import verify_conf, verify_pair


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*.jpg"))}


def test_deterministic_per_seed(tmp_path):
    a = main(SynthConfig(places=3, seed=5), tmp_path / "a", workers=1)
    b = main(SynthConfig(places=3, seed=5), tmp_path / "b", workers=2)
    c = main(SynthConfig(places=3, seed=6), tmp_path / "c", workers=1)
    assert _digest(a) == _digest(b) and len(_digest(a)) == 6
    assert set(_digest(a).values()).isdisjoint(_digest(c).values())


def test_same_place_pairs_get_many_more_inliers(city):
    ds = load_dataset(city)
    assert len(ds.database) == 40 and ds.database[0].zone == "33U"
    ex = get_extractor("rootsift")
    ids = [0, 7, 19, 33]
    fd = [ex(read_gray(ds.database[i].path)) for i in ids]
    fq = [ex(read_gray(ds.queries[i].path)) for i in ids]
    conf = verify_conf({"mode": "descriptors"})
    inl = np.array([[verify_pair(q.kpts, d.kpts, conf, q.desc, d.desc).num_inliers for d in fd] for q in fq])
    same, diff = np.diag(inl), inl[~np.eye(len(ids), dtype=bool)]
    assert same.min() >= 60, inl
    assert diff.max() <= 20, inl
    assert same.min() > 4 * diff.max()
