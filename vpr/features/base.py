"""The extractor interface: defaults merged with the caller's configuration, features with checked shapes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..errors import is_int, require
from ..images import resize_max_side
from ..registry import merge_conf


@dataclass
class Features:
    """Local features of one image: kpts [N, 4] float32 (x, y, scale, angle in degrees) in the resized
    image's pixels, desc [N, D] float32, and the resized image size (width, height)."""

    kpts: np.ndarray
    desc: np.ndarray
    size: tuple[int, int]

    def __post_init__(self):
        if (
            self.kpts.ndim != 2
            or self.kpts.shape[1] != 4
            or self.desc.ndim != 2
            or len(self.kpts) != len(self.desc)
        ):
            raise ValueError(f"bad feature shapes kpts {self.kpts.shape}, desc {self.desc.shape}")

    def __len__(self) -> int:
        return len(self.kpts)


class Extractor:
    """Base class: subclasses set name, dim, signed, default_conf and implement _extract(gray image).
    signed: whether descriptor components can be negative (SuperPoint, DISK, ALIKED: unit vectors with
    components in [-1, 1], stored as int8) or not (RootSIFT: in [0, 0.5], stored as uint8); the index
    stores, matches and encodes either (quantize_desc)."""

    name = "base"
    dim = 0
    signed = False
    default_conf: ClassVar[dict] = {"resize_max": 640, "max_keypoints": 2000}

    def __init__(self, conf: dict):
        self.conf = merge_conf(self.default_conf, conf, self.name)
        c = self.conf
        require(
            c.resize_max is None or is_int(c.resize_max, 32),
            "features.resize_max",
            c.resize_max,
            "an integer >= 32 or null",
        )
        require(is_int(c.max_keypoints, 1), "features.max_keypoints", c.max_keypoints, "an integer >= 1")

    def __call__(self, gray: np.ndarray) -> Features:
        """Features of a grayscale uint8 [H, W] image, after the resize policy."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected a grayscale uint8 image, got {gray.shape} {gray.dtype}")
        img, _ = resize_max_side(gray, self.conf.resize_max)
        kpts, desc = self._extract(img)
        return Features(kpts.astype(np.float32), desc.astype(np.float32), (img.shape[1], img.shape[0]))

    def _extract(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


# Descriptors are stored as 8-bit integers: unsigned ones (RootSIFT components are <= ~0.45) as uint8 x512,
# signed ones (unit vectors, components in [-1, 1]) as int8 x127. Queries go through the same rounding so
# that database and query words are assigned from identical values.
DESC_SCALE = 512.0
SIGNED_SCALE = 127.0


def quantize_desc(desc: np.ndarray, signed: bool = False) -> np.ndarray:
    """[N, D] float32 -> uint8 (unsigned, in [0, 0.5]) or int8 (signed, in [-1, 1]); values beyond the
    range are clipped to it (a unit vector's components never are)."""
    if signed:
        return np.clip(np.rint(desc * SIGNED_SCALE), -127, 127).astype(np.int8)
    return np.clip(np.rint(desc * DESC_SCALE), 0, 255).astype(np.uint8)


def dequantize_desc(desc_q: np.ndarray) -> np.ndarray:
    """uint8 or int8 -> [N, D] float32 (one allocation: scaling in place by the exact 1/512 or by 1/127)."""
    desc_q = np.asarray(desc_q)
    out = desc_q.astype(np.float32)
    out *= 1.0 / (SIGNED_SCALE if desc_q.dtype == np.int8 else DESC_SCALE)
    return out


def empty_desc(extractor: Extractor) -> np.ndarray:
    """[0, dim] of the type an extractor's descriptors are stored as (what a feature-less image has)."""
    return np.zeros((0, extractor.dim), np.int8 if extractor.signed else np.uint8)
