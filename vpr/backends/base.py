"""The interface every search backend implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from ..search import Prior, SearchView


class SearchBackend(ABC):
    """Top-k search over one index's database images; results are (scores, positions), best first,
    ties broken by the lower position, removed images never returned.

    The backend of a loaded index is told about every addition and removal after the write-ahead log
    has made it durable (`add`, `remove`), and once after loading (`sync`), so an operation a crash cut
    short is applied again (both must be idempotent). It reads the index only through its `SearchView`
    (kept current by the index) and the functions of `vpr.search`."""

    name: str = ""

    def __init__(self, view: SearchView, section: dict):
        self.view, self.section = view, section

    @classmethod
    def preflight(cls, conf: dict, index_dir: Path) -> None:
        """Fail early (before any extraction) when the backend cannot be used with this configuration."""

    @classmethod
    @abstractmethod
    def create(
        cls,
        conf: dict,
        index_dir: Path,
        staging: Path,
        ids: np.ndarray,
        latlon: np.ndarray,
        vectors: dict[str, np.ndarray],
        bovw: list[tuple[np.ndarray, np.ndarray]],
    ) -> dict:
        """Store a new version's vectors (ids [N], lat/lon [N, 2] NaN where unknown, global descriptors
        per kind [N, d], BoVW (words, unit weights) per image); returns the manifest's `backend` section."""

    def fold(self, staging: Path, ids, latlon, vectors, bovw) -> dict:
        """The backend section of a compacted version holding exactly these images (same arguments as
        `create`); by default the vectors are indexed anew."""
        return type(self).create(self.view.conf, self.view.root, staging, ids, latlon, vectors, bovw)

    @abstractmethod
    def global_search(
        self, kind: str, v: np.ndarray, k: int, prior: Prior | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest images to a global descriptor (inner product on unit vectors)."""

    @abstractmethod
    def bovw_search(
        self, words: np.ndarray, k: int, prior: Prior | None, max_postings: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """The k images of highest BoVW cosine similarity (> 0) to a query's visual words, those of
        posting lists longer than max_postings (> 0) left out (InvertedFile.query_vector)."""

    def add(self, pos: int) -> None:
        """The image at pos (a live addition already in the view) becomes searchable."""

    def remove(self, image_id: int) -> None:
        """The image stops being returned."""

    def sync(self) -> None:
        """Re-apply the live additions and removals (after loading)."""

    def problem(self) -> str | None:
        """Why searches would fail right now (for readiness probes), or None."""
        return None

    def close(self) -> None:
        """Release connections."""

    def describe(self) -> str:
        return self.name
