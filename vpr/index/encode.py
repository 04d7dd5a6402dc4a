"""Per-image encoding shared by the indexer and the query path: features -> words, VLAD."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..features import Features, get_extractor
from ..features.base import dequantize_desc, quantize_desc
from ..images import as_gray
from ..vlad import PCAWhitening, vlad
from ..vocab import TreeVocabulary, nearest

CODEBOOK_NAMES = ("bovw_top", "bovw_leaves", "vlad_centroids", "pca_mean", "pca_proj")  # vocab/NAME.npy


@dataclass
class Codebooks:
    """What an index learned from its training descriptors: BoVW tree, VLAD centroids, PCA-whitening."""

    bovw: TreeVocabulary
    vlad_centroids: np.ndarray
    pca: PCAWhitening | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        out = {
            "bovw_top": self.bovw.top,
            "bovw_leaves": self.bovw.leaves,
            "vlad_centroids": self.vlad_centroids,
        }
        if self.pca is not None:
            out |= {"pca_mean": self.pca.mean, "pca_proj": self.pca.proj}
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> Codebooks:
        pca = PCAWhitening(a["pca_mean"], a["pca_proj"]) if "pca_mean" in a else None
        return cls(TreeVocabulary(a["bovw_top"], a["bovw_leaves"]), a["vlad_centroids"], pca)


@dataclass
class Encoded:
    """One image: kpts [N, 4], desc [N, D] as stored (uint8 or int8), words [N] int32, vlad [K*D] (before PCA)."""

    kpts: np.ndarray
    desc: np.ndarray
    words: np.ndarray
    vlad: np.ndarray


def extract_local(extractor, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kpts [N, 4] float32, desc [N, D] uint8, or int8 for a signed feature) of an image (BGR or
    grayscale; features see grey)."""
    f: Features = extractor(as_gray(img))
    return f.kpts, quantize_desc(f.desc, extractor.signed)


def encode(kpts: np.ndarray, desc_u8: np.ndarray, books: Codebooks) -> Encoded:
    """Visual words and the raw VLAD of one image's stored features."""
    desc = dequantize_desc(desc_u8)
    words = books.bovw.assign(desc)
    v = vlad(desc, books.vlad_centroids, nearest(desc, books.vlad_centroids) if len(desc) else None)
    return Encoded(kpts, desc_u8, words, v)


def make_extractor(features_conf: dict):
    conf = {k: v for k, v in features_conf.items() if k != "name"}
    return get_extractor(features_conf["name"], conf)
