"""Network inputs for training, from image files, through the one preprocessing function of vpr."""

from __future__ import annotations

import numpy as np

from vpr.images import read_gray
from vpr.learned import preprocess


def load_inputs(paths, size: tuple[int, int]) -> np.ndarray:
    """[N, 3, H, W] float32 for image files."""
    return np.stack([preprocess(read_gray(p), size) for p in paths])
