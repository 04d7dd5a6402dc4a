"""One published version, loaded read-only: the arrays a build or a compaction wrote and the manifest
that checksums them. Nothing here changes after loading; the live additions and removals are the
live segment's (vpr.index.live), the positions' map the id map's (vpr.index.idmap)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import config, kinds
from ..bovw import InvertedFile
from ..errors import VprIndexError
from ..kinds import stored
from . import scene, store
from .encode import CODEBOOK_NAMES, Codebooks, make_extractor
from .scene import SceneArrays
from .xfeat import XFeatFeatures


class Version:
    """The version's images (0..N-1): metadata, codebooks, inverted file, each kind's global
    descriptors (memory-mapped) and model, local and tie-break features, and a model's poses."""

    def __init__(self, version_dir: Path, manifest: dict):
        self.dir, self.manifest = version_dir, manifest
        self.conf: dict = config.upgrade(manifest["config"])
        self.name: str = manifest["version"]
        self.images = store.ImageTable(version_dir / "images.sqlite")
        self.books = Codebooks.from_arrays(
            {n: store.load_array(version_dir / "vocab" / f"{n}.npy") for n in CODEBOOK_NAMES}
        )
        b = version_dir / "bovw"
        self.ivf = InvertedFile(
            *(store.load_array(b / f"{n}.npy", mmap=True) for n in ("ptr", "ids", "tf", "idf", "norms")),
            sqrt_tf=self.conf["bovw"]["sqrt_tf"],
        )
        self.vectors = {"vlad": store.load_array(version_dir / "vlad" / "vectors.npy", mmap=True)}
        self.encoders = {}  # each model kind's encoder (vpr.kinds), those the version has a folder of
        for kind in kinds.model_kinds():
            folder = version_dir / stored(kind)
            if folder.is_dir():
                from ..learned import LearnedEncoder

                self.vectors[kind] = store.load_array(folder / "vectors.npy", mmap=True)
                colour = (self.encoder_options(kind) or {}).get("colour")
                self.encoders[kind] = LearnedEncoder(folder / "model.onnx", colour=colour)
        self.local = store.local_features(version_dir / "local")
        self.xfeat = XFeatFeatures.load(version_dir / "xfeat")  # the tie-break's features (vpr.tiebreak)
        # poses and 3D points from a model (`vpr index --sfm`; vpr.pose), None without one
        self.scene = SceneArrays.load(version_dir / scene.FOLDER, self.local.offsets)
        self.extractor = make_extractor(self.conf["features"])
        self.size = len(self.images)
        sizes = {self.ivf.num_images, len(self.local.offsets) - 1, *(len(v) for v in self.vectors.values())}
        sizes |= {len(self.xfeat)} if self.xfeat is not None else set()
        sizes |= {len(self.scene)} if self.scene is not None else set()
        if sizes != {self.size}:
            raise VprIndexError(
                f"{version_dir}: component sizes disagree; the index is inconsistent, rebuild it"
            )

    def __len__(self) -> int:
        return self.size

    def encoder_options(self, kind: str) -> dict | None:
        """The options a model kind's descriptors were computed with ({"colour": ...}; None: the model's
        defaults, an index of an older version)."""
        path = self.dir / stored(kind) / "encoder.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def file_sizes(self) -> dict[str, int]:
        """Bytes of every file of the version, by path relative to it."""
        return {rel: f["bytes"] for rel, f in self.manifest["files"].items()}

    def features(self, pos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(kpts [n, 4], words [n], desc [n, D] or None) of the version's image at pos."""
        return self.local.get(pos)

    def xfeat_features(self, pos: int) -> tuple[np.ndarray, np.ndarray]:
        """(XFeat kpts [n, 2], desc [n, 64] int8) of the version's image at pos."""
        return self.xfeat.get(pos)

    def close(self) -> None:
        self.images.close()
