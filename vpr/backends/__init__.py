"""Search backends: the engine that holds an index's global descriptors (VLAD, NetVLAD) and BoVW vectors
and answers top-k searches, with the position prior as a filter.

`faiss` (embedded: faiss files + the memory-mapped inverted file, the default) and `milvus` (pymilvus:
a Milvus Lite file or a Milvus server/cluster, for databases beyond one machine). Whatever the backend,
the index directory keeps the metadata, vocabularies, local features for re-ranking and the write-ahead
log, so the query pipeline, the evaluator and the service do not change.
"""

from __future__ import annotations

from ..registry import Registry
from ..search import Prior
from .base import SearchBackend

BACKENDS: Registry[type[SearchBackend]] = Registry(
    "search backend",
    {"faiss": "vpr.backends.faiss_backend:FaissBackend", "milvus": "vpr.backends.milvus:MilvusBackend"},
)


def get_backend(name: str) -> type[SearchBackend]:
    """The backend class registered under name; unknown names fail with the valid list."""
    return BACKENDS.get(name)


__all__ = ["BACKENDS", "Prior", "SearchBackend", "get_backend"]
