"""Ragged arrays: one image's rows of a per-image array (keypoints, words, descriptors) stored back to back
with an offsets array, image i owning rows offsets[i]:offsets[i+1]. The one place the layout is written."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def pack(parts: list[np.ndarray], empty: np.ndarray, dtype=None) -> tuple[np.ndarray, np.ndarray]:
    """(offsets [n + 1] int64, rows [sum, ...]) of parts; empty (an array of the rows' shape with no rows)
    when there are none; dtype: the rows' type (default: as given)."""
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts], dtype=np.int64)]).astype(np.int64)
    rows = np.concatenate(parts) if parts else empty
    return offsets, rows if dtype is None else rows.astype(dtype, copy=False)


@dataclass
class Ragged:
    """Packed rows and their offsets (either may be memory-mapped)."""

    offsets: np.ndarray
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> np.ndarray:
        return self.rows[int(self.offsets[i]) : int(self.offsets[i + 1])]

    def split(self) -> list[np.ndarray]:
        return [self[i] for i in range(len(self))]
