"""SIFT with the RootSIFT mapping (Arandjelovic & Zisserman, CVPR 2012): L1-normalise, then square root."""

from __future__ import annotations

from typing import ClassVar

import cv2
import numpy as np

from .base import Extractor


def rootsift(desc: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """[N, 128] SIFT -> RootSIFT; Euclidean distance then equals the Hellinger kernel on the originals."""
    desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + eps)
    return np.sqrt(desc).astype(np.float32)


class RootSIFT(Extractor):
    name = "rootsift"
    dim = 128
    default_conf: ClassVar[dict] = {"resize_max": 640, "max_keypoints": 2000, "contrast_threshold": 0.02}

    def __init__(self, conf: dict):
        super().__init__(conf)
        self._sift = cv2.SIFT_create(
            nfeatures=int(self.conf.max_keypoints), contrastThreshold=float(self.conf.contrast_threshold)
        )

    def _extract(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kps, desc = self._sift.detectAndCompute(img, None)
        if not kps or desc is None:
            return np.zeros((0, 4), np.float32), np.zeros((0, self.dim), np.float32)
        # OpenCV may return a few more than nfeatures (ties in response); keep the cap exact
        kps, desc = kps[: self.conf.max_keypoints], desc[: self.conf.max_keypoints]
        kpts = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], np.float32)
        return kpts, rootsift(desc)
