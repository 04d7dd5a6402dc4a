"""XFeat sparse features with onnxruntime (no torch), for the geometric tie-break among near-equal candidates
(`vpr.tiebreak`). The model is exported once by `training.xfeat_export`; here the best keypoints of its score
map are picked and their descriptors sampled (bilinear) from the dense map, as XFeat's detectAndCompute does."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..products import dot_int8

QUANT = 127.0  # unit descriptors are stored as int8 (x 127): 64 bytes a keypoint


class XFeatExtractor:
    """Image (BGR [H, W, 3] or grey [H, W] uint8) -> (keypoints [N, 2] float32, descriptors [N, 64] int8),
    N <= max_keypoints, best first. The image is resized so its longer side is long_side (small frames are
    upsampled), sides floored to multiples of 32; keypoints are in that resized image's pixels, so RANSAC
    thresholds mean the same whatever size the original had."""

    def __init__(self, model_path: str | Path, long_side: int = 640, max_keypoints: int = 1024, threads=None):
        from ..runtime import onnx_session

        path = Path(model_path)
        self.session = onnx_session(path, threads, "no such XFeat model")
        self.path, self.long_side, self.max_keypoints = path, int(long_side), int(max_keypoints)

    def __call__(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        grey = _channel_mean(img)
        w, h = self.frame_size(*grey.shape)
        down = self.long_side < max(grey.shape)
        grey = cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA if down else cv2.INTER_LINEAR)
        scores, dense = self.session.run(None, {"image": grey[None, None]})
        flat = scores.ravel()
        idx = np.flatnonzero(flat > 0)
        if len(idx) > self.max_keypoints:
            idx = idx[np.argpartition(-flat[idx], self.max_keypoints - 1)[: self.max_keypoints]]
        idx = idx[np.argsort(-flat[idx], kind="stable")]
        y, x = np.divmod(idx, w)
        desc = sample(dense, x / max(w - 1, 1), y / max(h - 1, 1))
        kpts = np.stack([x, y], axis=1).astype(np.float32)
        return kpts, np.round(desc * QUANT).astype(np.int8)

    def frame_size(self, h0: int, w0: int) -> tuple[int, int]:
        """(width, height) of the image the network sees for an h0 x w0 one: its keypoints' frame."""
        s = self.long_side / max(h0, w0)
        return max(32, int(w0 * s) // 32 * 32), max(32, int(h0 * s) // 32 * 32)


def _channel_mean(img: np.ndarray) -> np.ndarray:
    """The float32 mean of the colour channels (the image itself when grey): the value numpy's float mean
    gives, from an exact integer sum (4x cheaper on a 2048-px photo)."""
    if img.ndim == 2:
        return img.astype(np.float32)
    total = img[..., 0].astype(np.uint16) + img[..., 1] + img[..., 2]
    return total.astype(np.float32) / np.float32(3)


def sample(dense: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[N, C] unit vectors bilinearly sampled from dense [C, h, w] at relative positions u, v in [0, 1]
    (the grid convention of XFeat's interpolator: align_corners False)."""
    _, h, w = dense.shape
    fx, fy = u * w - 0.5, v * h - 0.5
    x0, y0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    ax, ay = np.clip(fx - x0, 0, 1), np.clip(fy - y0, 0, 1)
    x0c, x1c = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    out = (
        dense[:, y0c, x0c] * (1 - ax) * (1 - ay)
        + dense[:, y0c, x1c] * ax * (1 - ay)
        + dense[:, y1c, x0c] * (1 - ax) * ay
        + dense[:, y1c, x1c] * ax * ay
    ).T
    return out / (np.linalg.norm(out, axis=1, keepdims=True) + 1e-12)


def mutual_matches(desc0: np.ndarray, desc1: np.ndarray) -> np.ndarray:
    """Mutual nearest neighbours by cosine of two int8 descriptor sets: matches [M, 2]. The products are
    exact integers (vpr.products), so equal similarities go to the first index, as a float argmax would."""
    if len(desc0) == 0 or len(desc1) == 0:
        return np.zeros((0, 2), np.int64)
    p = dot_int8(desc0, desc1)
    bits = max(1, (len(desc0) - 1).bit_length())
    if (desc0.shape[1] * 128 * 128 + 1) << bits < 2**31:  # |a . b| <= 128^2 per dimension
        # each product times 2^bits plus (rows - 1 - its row), in place: the row maxima stay where they
        # were, and a column's maximum is now unique, at the first row that had it (what argmax(0)
        # gives, at a tenth of its cost: no strided reduction and no second product)
        p <<= bits
        p += np.arange(len(p) - 1, -1, -1, dtype=p.dtype)[:, None]
        ab = p.argmax(1)
        keep = np.flatnonzero(p[np.arange(len(p)), ab] == p.max(0)[ab])
        return np.stack([keep, ab[keep]], axis=1).astype(np.int64)
    # descriptors too long (or too many rows) to leave int32 room for the row: the way back by a second
    # product, only for the rows of desc1 that some row of desc0 chose (a column argmax is 4x slower)
    ab = p.argmax(1)
    targets = np.unique(ab)
    ba = np.full(len(desc1), -1, np.int64)
    ba[targets] = dot_int8(desc1[targets], desc0).argmax(1)
    keep = np.flatnonzero(ba[ab] == np.arange(len(ab)))
    return np.stack([keep, ab[keep]], axis=1).astype(np.int64)
