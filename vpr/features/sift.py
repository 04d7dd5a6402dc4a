"""SIFT with the RootSIFT mapping (Arandjelovic & Zisserman, CVPR 2012): L1-normalise, then square root."""

from __future__ import annotations

from typing import ClassVar

import cv2
import numpy as np

from ..errors import is_int, is_number, require
from .base import Extractor


def rootsift(desc: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """[N, 128] SIFT -> RootSIFT; Euclidean distance then equals the Hellinger kernel on the originals."""
    desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + eps)
    return np.sqrt(desc).astype(np.float32)


class RootSIFT(Extractor):
    """OpenCV SIFT + RootSIFT. first_octave 0 (VLFeat's default, ours) starts the scale space at the
    image's own resolution; -1 (OpenCV's and COLMAP's choice) starts from the image doubled in size,
    which adds the smallest-scale keypoints (about twice as many) at about four times the cost. Images
    whose longer side is below double_below pixels are doubled anyway: the cost is small there and the
    image's own resolution would leave few keypoints (a 64 x 32 frame: ~4 instead of ~19)."""

    name = "rootsift"
    dim = 128
    default_conf: ClassVar[dict] = {
        "resize_max": 640,
        "max_keypoints": 2000,
        "contrast_threshold": 0.01,
        "first_octave": 0,
        "double_below": 320,
    }

    def __init__(self, conf: dict):
        super().__init__(conf)
        c = self.conf
        fo = c.first_octave
        require(fo in (-1, 0) and not isinstance(fo, bool), "features.first_octave", fo, "-1 or 0")
        require(
            is_number(c.contrast_threshold, 0),
            "features.contrast_threshold",
            c.contrast_threshold,
            "a number >= 0",
        )
        require(
            is_int(c.double_below, 0), "features.double_below", c.double_below, "an integer >= 0 (pixels)"
        )
        self._sift = cv2.SIFT_create(
            nfeatures=int(self.conf.max_keypoints), contrastThreshold=float(self.conf.contrast_threshold)
        )

    def _extract(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = img.shape
        if self.conf.first_octave == 0 and max(h, w) >= self.conf.double_below and min(h, w) >= 2:
            # OpenCV always doubles its input first: giving it the image halved (pixel areas averaged)
            # makes its first octave the image's own resolution, blur ~1.6 px as SIFT expects there
            small = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            sx, sy = w / (w // 2), h / (h // 2)
        else:
            small, sx, sy = img, 1.0, 1.0
        kps, desc = self._sift.detectAndCompute(small, None)
        if not kps or desc is None:
            return np.zeros((0, 4), np.float32), np.zeros((0, self.dim), np.float32)
        # OpenCV may return a few more than nfeatures (ties in response); keep the cap exact
        kps, desc = kps[: self.conf.max_keypoints], desc[: self.conf.max_keypoints]
        kpts = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], np.float32)
        if small is not img:
            # back to the input's pixels: OpenCV's doubling puts the halved image's pixel i at 2i + 0.5
            # and reports x / 2, i.e. 0.25 px too far; the halved pixel i is centred on (i + 0.5) s - 0.5
            kpts[:, 0] = (kpts[:, 0] + 0.25) * sx - 0.5
            kpts[:, 1] = (kpts[:, 1] + 0.25) * sy - 0.5
            kpts[:, 2] *= (sx + sy) / 2
        return kpts, rootsift(desc)
