"""One image's features as the index keeps them, the same record from extraction to the chunk cache, a
version's arrays, the live log and compaction; and the failure that names an image that could not be read.

A model kind's descriptor (vpr.kinds) travels in `descriptors`, keyed by kind, so adding a kind changes
nothing here; VLAD, made from the local features once the codebooks exist, is its own field."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import kinds

NO_XFEAT = (np.zeros((0, 2), np.float32), np.zeros((0, 64), np.int8))


@dataclass
class ImageFeatures:
    """kpts [N, 4] float32 and desc [N, D] uint8 (None: not stored) of the local features; each model
    kind's global descriptor [d] (vpr.kinds: learned, ...); XFeat's (kpts [M, 2], desc [M, 64] int8) for the tie-break; and, once encoded with an
    index's codebooks, the visual words [N] and the PCA-whitened VLAD [d']; in a model-backed index, the
    image's pose and its keypoints' 3D points (scene; never in the live log: an addition has none)."""

    kpts: np.ndarray
    desc: np.ndarray | None
    descriptors: dict[str, np.ndarray] = field(default_factory=dict)
    xfeat: tuple[np.ndarray, np.ndarray] | None = None
    words: np.ndarray | None = None
    vlad: np.ndarray | None = None
    scene: object | None = None  # vpr.index.scene.ImageScene: its pose and 3D points (a model-backed index)

    def encoded(self, words: np.ndarray, vlad: np.ndarray) -> ImageFeatures:
        return replace(self, words=words, vlad=vlad)

    @property
    def learned(self) -> np.ndarray | None:
        """The learned kind's descriptor (the one the tie-break, sequences and loops read), if any."""
        return self.descriptors.get("learned")

    def vector(self, kind: str) -> np.ndarray | None:
        """The global descriptor of a kind (vlad, or a model kind)."""
        return self.vlad if kind == "vlad" else self.descriptors.get(kind)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The named arrays of one image (an addition's file in the live log); each model kind's
        descriptor under its stored name (vpr.kinds)."""
        out = {"kpts": self.kpts, "words": self.words, "vlad": self.vlad}
        out |= {"desc": self.desc} if self.desc is not None else {}
        out |= {kinds.stored(k): v for k, v in self.descriptors.items()}
        out |= {"xkpts": self.xfeat[0], "xdesc": self.xfeat[1]} if self.xfeat is not None else {}
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ImageFeatures:
        found = {k: a.get(kinds.stored(k), a.get(k)) for k in kinds.model_kinds()}
        descriptors = {k: v for k, v in found.items() if v is not None}
        xfeat = (a["xkpts"], a["xdesc"]) if "xkpts" in a else None
        return cls(a["kpts"], a.get("desc"), descriptors, xfeat, a.get("words"), a.get("vlad"))


@dataclass(frozen=True)
class ExtractionFailure:
    """An image the indexer could not read: its path and why (the error's one line)."""

    path: str
    reason: str

    def __str__(self) -> str:
        return self.reason if self.path in self.reason else f"{self.path}: {self.reason}"
