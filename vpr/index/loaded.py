"""A loaded index version: metadata, codebooks, inverted file, VLAD vectors + faiss, local features (mmap)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from ..bovw import InvertedFile
from ..errors import IndexError_
from ..log import logger
from . import store
from .encode import Codebooks, make_extractor


def _load(path: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise IndexError_(f"{path}: unreadable array ({exc})") from None


@dataclass
class LocalFeatures:
    """Database keypoints/words/descriptors, concatenated; image i owns rows offsets[i]:offsets[i+1]."""

    offsets: np.ndarray
    kpts: np.ndarray
    words: np.ndarray
    desc: np.ndarray | None

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.kpts[a:b], self.words[a:b], None if self.desc is None else self.desc[a:b]


class Index:
    """Everything a query needs, loaded from one verified version directory."""

    def __init__(self, version_dir: Path, manifest: dict):
        self.dir, self.manifest = version_dir, manifest
        self.conf: dict = manifest["config"]
        self.version: str = manifest["version"]
        self.images = store.read_images_db(version_dir / "images.sqlite")
        names = ("bovw_top", "bovw_leaves", "vlad_centroids", "pca_mean", "pca_proj")
        self.books = Codebooks.from_arrays({n: _load(version_dir / "vocab" / f"{n}.npy") for n in names})
        b = version_dir / "bovw"
        self.ivf = InvertedFile(*(_load(b / f"{n}.npy", mmap=True) for n in ("ptr", "ids", "tf", "idf", "norms")),
                                sqrt_tf=self.conf["bovw"]["sqrt_tf"])
        self.vlad_vectors = _load(version_dir / "vlad" / "vectors.npy", mmap=True)
        try:
            self.ann = faiss.read_index(str(version_dir / "vlad" / "ann.faiss"))
        except RuntimeError as exc:
            raise IndexError_(f"{version_dir / 'vlad' / 'ann.faiss'}: unreadable faiss index ({exc})") from None
        loc = version_dir / "local"
        desc_path = loc / "desc.npy"
        self.local = LocalFeatures(_load(loc / "offsets.npy"), _load(loc / "kpts.npy", True),
                                   _load(loc / "words.npy", True), _load(desc_path, True) if desc_path.is_file() else None)
        self.extractor = make_extractor(self.conf["features"])
        self.positions = np.array([[np.nan if r["lat"] is None else r["lat"], np.nan if r["lon"] is None else r["lon"]]
                                   for r in self.images], float).reshape(-1, 2)
        if not (len(self.images) == self.ivf.num_images == len(self.vlad_vectors) == self.ann.ntotal
                == len(self.local.offsets) - 1):
            raise IndexError_(f"{version_dir}: component sizes disagree; the index is inconsistent, rebuild it")

    @classmethod
    def load(cls, path: str | Path, verify: bool = True) -> Index:
        """Load the live version of an index directory (or a version directory) after checking its files."""
        version_dir = store.current_version(Path(path))
        manifest = store.load_manifest(version_dir, verify=verify)
        index = cls(version_dir, manifest)
        logger.info("loaded index %s (%d images, %d BoVW words, VLAD %d-d, ANN %s) from %s", index.version,
                    len(index), index.books.bovw.size, index.vlad_vectors.shape[1], type(index.ann).__name__,
                    version_dir)
        return index

    def __len__(self) -> int:
        return len(self.images)
