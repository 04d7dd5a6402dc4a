"""Positions and image ids, where each image was taken and whether it is still there.

Positions (`pos`) index the arrays: 0..N-1 are the version's images, N.. the live additions in the
order they were logged. Image ids are the stable external names (equal to positions in a freshly built
index, kept across compaction, with gaps after it). Each change grows the map in amortised O(1): it is
never rebuilt at the size of the index.
"""

from __future__ import annotations

import numpy as np

from ..grow import Grow
from .store import ImageTable


class IdMap:
    """The positions' ids, latlon ([P, 2], NaN = unknown) and alive flags, the version's then the live
    additions'. removed: the live segment's set of removed ids (read, never changed here)."""

    def __init__(self, images: ImageTable, removed: set[int]):
        self.images, self.removed = images, removed
        self.num_base = len(images)
        self._latlon = Grow((2,), np.float64, images.latlon)
        self._alive = Grow((), bool, np.ones(self.num_base, bool))
        self._live_ids = Grow((), np.int64)
        self._live_pos: dict[int, int] = {}
        self.top_live_id = -1
        self.has_positions = bool(np.isfinite(self._latlon.view()[:, 0]).any())

    # views of the current buffers (an addition may move them: read them again after a change)
    @property
    def latlon(self) -> np.ndarray:
        return self._latlon.view()

    @property
    def alive(self) -> np.ndarray:
        return self._alive.view()

    @property
    def live_ids(self) -> np.ndarray:
        return self._live_ids.view()

    def __len__(self) -> int:
        """Positions, removed ones included."""
        return len(self._alive)

    def apply(self, op: dict) -> None:
        """One applied operation: an addition appends its position, a removal clears its alive flag."""
        if op["op"] == "add":
            row, image_id = op["row"], int(op["id"])
            latlon = (
                np.nan if row.get("lat") is None else row["lat"],
                np.nan if row.get("lon") is None else row["lon"],
            )
            self._live_pos[image_id] = len(self._alive)
            self._latlon.append(latlon)
            self._alive.append(image_id not in self.removed)
            self._live_ids.append(image_id)
            self.top_live_id = max(self.top_live_id, image_id)
            self.has_positions = self.has_positions or bool(np.isfinite(latlon[0]))
        elif op["op"] == "remove":
            pos = self.pos_of(int(op["id"]))
            if pos is not None:
                self._alive.view()[pos] = False

    def pos_of(self, image_id: int) -> int | None:
        """The position of an image id (version or live addition, removed or not), or None."""
        pos = self.images.pos_of(image_id)
        return self._live_pos.get(image_id) if pos is None else pos

    def pos_of_ids(self, ids: np.ndarray) -> np.ndarray:
        """Positions of many image ids, -1 for an id the index does not hold."""
        ids = np.asarray(ids, np.int64)
        out = self.images.pos_of_ids(ids)
        missing = out < 0
        out[missing] = [self._live_pos.get(int(i), -1) for i in ids[missing]]
        return out

    def ids_of(self, positions) -> np.ndarray:
        """Image ids of positions."""
        pos = np.asarray(positions, np.int64)
        base = pos < self.num_base
        out = np.empty(len(pos), np.int64)
        out[base] = self.images.ids[pos[base]]
        out[~base] = self.live_ids[pos[~base] - self.num_base]
        return out

    def is_added(self, image_id: int) -> bool:
        """Whether an image id is a live addition (not in the version)."""
        return image_id in self._live_pos

    def top_id(self) -> int:
        """The highest id the version or a live addition holds (-1: none)."""
        return max(int(self.images.ids[-1]) if self.num_base else -1, self.top_live_id)

    def map_points(self, limit: int) -> list[list]:
        """[[id, lat, lon], ...] of the live images with a position, evenly subsampled to limit."""
        latlon = self.latlon
        pos = np.nonzero(self.alive & ~np.isnan(latlon[:, 0]))[0]
        if len(pos) > limit:
            pos = pos[np.linspace(0, len(pos) - 1, limit).astype(int)]
        ids = self.ids_of(pos)
        return [[int(i), float(latlon[p, 0]), float(latlon[p, 1])] for i, p in zip(ids, pos)]
