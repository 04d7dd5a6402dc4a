"""vpr.features.base: descriptors stored as 8-bit integers, signed ones (SuperPoint, DISK, ALIKED-like)
kept signed, not clipped; a signed local feature indexes, matches and verifies like RootSIFT."""

import numpy as np
import pytest

from tests.helpers import query_paths
from vpr import config
from vpr.datasets import load_dataset
from vpr.features import EXTRACTORS
from vpr.features.base import dequantize_desc, quantize_desc
from vpr.features.sift import RootSIFT
from vpr.images import read_image
from vpr.index import Index, build
from vpr.retrieval import Retriever


def test_unsigned_and_signed_descriptors_round_trip_within_half_a_step():
    rng = np.random.default_rng(0)
    unsigned = rng.random((50, 128), np.float32) * 0.45
    q = quantize_desc(unsigned)
    assert q.dtype == np.uint8
    assert np.abs(dequantize_desc(q) - unsigned).max() <= 0.5 / 512 + 1e-7
    signed = rng.standard_normal((50, 128)).astype(np.float32)
    signed /= np.linalg.norm(signed, axis=1, keepdims=True)
    q = quantize_desc(signed, signed=True)
    assert q.dtype == np.int8 and (q < 0).any()
    assert np.abs(dequantize_desc(q) - signed).max() <= 0.5 / 127 + 1e-7
    # the bug: signed components were clipped to [0, 255/512], every negative one lost
    assert np.abs(dequantize_desc(quantize_desc(signed)) - signed).max() > 0.1


class SignedSIFT(RootSIFT):
    """RootSIFT with every other component's sign flipped: a signed unit descriptor whose distances (and
    so matches) are RootSIFT's own, so what changes is only how it is stored."""

    name = "signed-test"
    signed = True

    def _extract(self, img):
        kpts, desc = super()._extract(img)
        return kpts, desc * np.where(np.arange(desc.shape[1]) % 2, -1.0, 1.0).astype(np.float32)


def test_a_signed_local_feature_indexes_and_verifies_like_rootsift(city, city_index, tmp_path, monkeypatch):
    monkeypatch.setitem(EXTRACTORS._entries, "signed-test", SignedSIFT)  # one worker: in this process
    base = config.resolve("default", {"learned": {"enabled": False}, "xfeat": {"enabled": False}})
    conf = {**base, "features": {**base["features"], "name": "signed-test"}}
    build.main(conf, load_dataset(city), tmp_path / "signed", workers=1)
    with Index.load(tmp_path / "signed") as signed, Index.load(city_index) as plain:
        kpts, _, desc = signed.features(0)
        assert desc.dtype == np.int8 and (desc < 0).any() and len(desc) == len(kpts) > 0
        r_signed, r_plain = Retriever(signed), Retriever(plain)
        for path in query_paths(city)[:4]:
            img = read_image(path)
            a = r_signed.query(img, method="bovw", top_k=1).matches[0]
            b = r_plain.query(img, method="bovw", top_k=1).matches[0]
            assert a.name == b.name and path.name.split("@")[-3] in a.name
            # the same matches up to the one rounding step: inliers within a few of RootSIFT's
            assert a.inliers >= 12 and a.inliers == pytest.approx(b.inliers, rel=0.15, abs=3)
