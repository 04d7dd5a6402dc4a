"""The tie-break's XFeat features of every database image: stored beside the version's other per-image
arrays (INDEX/vNNNN/xfeat/), written by `vpr index` and `vpr compact`, read by the tie-break
(`vpr.tiebreak`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..features.xfeat import XFeatExtractor
from ..ragged import Ragged, pack
from . import store
from .record import NO_XFEAT


@dataclass
class XFeatFeatures:
    """Every database image's XFeat keypoints and int8 descriptors, memory-mapped (INDEX/vNNNN/xfeat/), and
    the options ({long_side, max_keypoints}) they were extracted with."""

    kpts: Ragged  # [n, 2] float32 per image
    desc: Ragged  # [n, 64] int8 per image
    folder: Path
    options: dict
    _extractor: XFeatExtractor | None = field(default=None, repr=False)

    def extractor(self) -> XFeatExtractor:
        """The extractor these features were made with (the folder's model, the options), made on first use."""
        if self._extractor is None:
            o = self.options
            self._extractor = XFeatExtractor(self.folder / "model.onnx", o["long_side"], o["max_keypoints"])
        return self._extractor

    def __len__(self) -> int:
        return len(self.kpts)

    def get(self, pos: int) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.kpts[pos]), np.asarray(self.desc[pos])

    @classmethod
    def load(cls, folder: Path) -> XFeatFeatures | None:
        if not (folder / "offsets.npy").is_file():
            return None
        offsets, kpts, desc = (
            store.load_array(folder / f"{n}.npy", mmap=True) for n in ("offsets", "kpts", "desc")
        )
        options = json.loads((folder / "extractor.json").read_text())
        return cls(Ragged(offsets, kpts), Ragged(offsets, desc), folder=folder, options=options)

    @staticmethod
    def write(folder: Path, feats: list[tuple[np.ndarray, np.ndarray]], model: Path, options: dict) -> None:
        """The arrays of feats (one (kpts, desc) per image, in position order), the model, the options."""
        offsets, kpts = pack([k for k, _ in feats], NO_XFEAT[0], np.float32)
        store.save_array(folder / "offsets.npy", offsets)
        store.save_array(folder / "kpts.npy", kpts)
        store.save_array(folder / "desc.npy", pack([d for _, d in feats], NO_XFEAT[1], np.int8)[1])
        store.place_model(model, folder / "model.onnx")
        (folder / "extractor.json").write_text(json.dumps(options))
