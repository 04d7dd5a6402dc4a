"""The codebooks of a new index: VLAD centroids and the BoVW vocabulary tree trained on a sample of the
database's descriptors, or those of another index reused (`vpr index --vocabulary`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..features.base import dequantize_desc
from ..log import logger
from ..vocab import TreeVocabulary, kmeans, tree_shape
from . import store
from .encode import CODEBOOK_NAMES, Codebooks


def _sample(descs: list[np.ndarray], n_max: int, seed: int) -> np.ndarray:
    """n_max descriptors drawn at random (in random order, so any prefix is a fair sample too), gathered
    image by image: the database's descriptors are never concatenated."""
    offs = np.concatenate([[0], np.cumsum([len(d) for d in descs], dtype=np.int64)])
    pick = np.random.default_rng(seed).permutation(int(offs[-1]))[:n_max]
    owner = np.searchsorted(offs, pick, side="right") - 1
    like = descs[0] if descs else np.zeros((0, 0), np.uint8)  # the stored type (uint8, or int8: signed)
    out = np.empty((len(pick), like.shape[1]), like.dtype)
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(descs) + 1))
    for i in np.nonzero(np.diff(bounds))[0]:
        rows = order[bounds[i] : bounds[i + 1]]
        out[rows] = descs[i][pick[rows] - offs[i]]
    return dequantize_desc(out)


def train_codebooks(descs: list[np.ndarray], conf: dict) -> Codebooks:
    """VLAD centroids and the BoVW tree from a sample of the database descriptors."""
    total = sum(len(d) for d in descs)
    vconf, bconf, seed = conf["vlad"], conf["bovw"], conf["seed"]
    if total < vconf["centroids"] * 4:
        raise DatasetError(
            f"only {total} local features in the database, too few to train "
            f"{vconf['centroids']} VLAD centroids; add images or pass --vocabulary"
        )
    centroids = kmeans(_sample(descs, vconf["train_max_descriptors"], seed), vconf["centroids"], 20, seed)
    k1, k2 = tree_shape(bconf["words"], min(total, bconf["train_max_descriptors"]))
    tree = TreeVocabulary.train(_sample(descs, bconf["train_max_descriptors"], seed + 1), k1, k2, seed=seed)
    return Codebooks(tree, centroids)


def load_vocabulary(path: Path) -> Codebooks:
    """The codebooks of another index (its live version), to index a database too small to train its own."""
    version = store.current_version(path)
    store.load_manifest(version)
    arrays = {
        n: np.load(version / "vocab" / f"{n}.npy", allow_pickle=False)
        for n in CODEBOOK_NAMES
        if (version / "vocab" / f"{n}.npy").is_file()
    }
    logger.info(
        "reusing the vocabulary of %s (%d BoVW words, %d VLAD centroids)",
        version,
        arrays["bovw_leaves"].shape[0] * arrays["bovw_leaves"].shape[1],
        len(arrays["vlad_centroids"]),
    )
    return Codebooks.from_arrays(arrays)
