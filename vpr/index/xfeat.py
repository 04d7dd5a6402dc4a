"""The tie-break's XFeat features of every database image: stored beside the version's other per-image
arrays (INDEX/vNNNN/xfeat/), written by `vpr index` and `vpr compact`, read by the tie-break
(`vpr.tiebreak`)."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..features.xfeat import XFeatExtractor
from . import store


@dataclass
class XFeatFeatures:
    """Every database image's XFeat keypoints and int8 descriptors, memory-mapped (INDEX/vNNNN/xfeat/), and
    the options ({long_side, max_keypoints}) they were extracted with."""

    offsets: np.ndarray
    kpts: np.ndarray  # [total, 2] float32
    desc: np.ndarray  # [total, 64] int8
    folder: Path
    options: dict
    _extractor: XFeatExtractor | None = field(default=None, repr=False)

    def extractor(self) -> XFeatExtractor:
        """The extractor these features were made with (the folder's model, the options), made on first use."""
        if self._extractor is None:
            o = self.options
            self._extractor = XFeatExtractor(self.folder / "model.onnx", o["long_side"], o["max_keypoints"])
        return self._extractor

    def get(self, pos: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = int(self.offsets[pos]), int(self.offsets[pos + 1])
        return np.asarray(self.kpts[a:b]), np.asarray(self.desc[a:b])

    @classmethod
    def load(cls, folder: Path) -> XFeatFeatures | None:
        if not (folder / "offsets.npy").is_file():
            return None
        arrays = (store.load_array(folder / f"{n}.npy", mmap=True) for n in ("offsets", "kpts", "desc"))
        return cls(*arrays, folder=folder, options=json.loads((folder / "extractor.json").read_text()))

    @staticmethod
    def write(folder: Path, feats: list[tuple[np.ndarray, np.ndarray]], model: Path, options: dict) -> None:
        """The arrays of feats (one (kpts, desc) per image, in position order), the model, the options."""
        counts = np.array([len(k) for k, _ in feats], np.int64)
        store.save_array(folder / "offsets.npy", np.concatenate([[0], np.cumsum(counts)]))
        store.save_array(
            folder / "kpts.npy",
            np.concatenate([k for k, _ in feats] or [np.zeros((0, 2))]).astype(np.float32),
        )
        store.save_array(
            folder / "desc.npy", np.concatenate([d for _, d in feats] or [np.zeros((0, 64))]).astype(np.int8)
        )
        shutil.copyfile(model, folder / "model.onnx")
        (folder / "extractor.json").write_text(json.dumps(options))
