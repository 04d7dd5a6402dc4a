"""vpr.features.sift: RootSIFT keypoints where the blobs are."""

import numpy as np
import pytest

from vpr.datasets import load_dataset
from vpr.errors import ConfigError
from vpr.features import get_extractor


def test_first_octave_zero_finds_blobs_where_they_are(city):
    """Gaussian blobs at known sub-pixel centres: keypoints of the halved-input scale space land on them
    (OpenCV's own doubled octave is 0.25 px off; the mapping back corrects it)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    centres = np.array(
        [
            (40 + 80 * i + rng.uniform(-5, 5), 40 + 80 * j + rng.uniform(-5, 5))
            for j in range(6)
            for i in range(8)
        ]
    )
    img = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * rng.uniform(3, 6) ** 2)) for x, y in centres)
    f = get_extractor("rootsift")(np.clip(img * 200 + 20, 0, 255).astype(np.uint8))
    d = np.linalg.norm(f.kpts[:, None, :2] - centres[None], axis=2)
    on_blob = d.min(axis=1) < 3
    err = f.kpts[on_blob, :2] - centres[d.argmin(axis=1)[on_blob]]
    assert len(np.unique(d.argmin(axis=1)[on_blob])) >= 0.9 * len(centres), "nearly every blob is found"
    assert np.abs(err.mean(axis=0)).max() < 0.05 and np.median(np.linalg.norm(err, axis=1)) < 0.1, err
    # the full scale space finds the same image's keypoints, and more of them
    import cv2

    from vpr.images import read_gray

    gray = read_gray(load_dataset(city).database[3].path)
    ours, doubled = get_extractor("rootsift")(gray), get_extractor("rootsift", {"first_octave": -1})(gray)
    assert ours.size == doubled.size == (640, 480) and 200 < len(ours) < len(doubled)
    # a small image (a 64 x 32 frame) is doubled anyway: the same keypoints as the full scale space
    tiny = cv2.resize(gray, (64, 32), interpolation=cv2.INTER_AREA)
    a, b = get_extractor("rootsift")(tiny), get_extractor("rootsift", {"first_octave": -1})(tiny)
    assert len(a) > 5 and np.array_equal(a.kpts, b.kpts)
    with pytest.raises(ConfigError, match="first_octave must be -1 or 0"):
        get_extractor("rootsift", {"first_octave": 1})
