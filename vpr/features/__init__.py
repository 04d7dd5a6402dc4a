"""Local feature extractors, looked up by name."""

from __future__ import annotations

from ..registry import Registry
from .base import Extractor, Features
from .sift import RootSIFT

EXTRACTORS: Registry[type[Extractor]] = Registry("features", {"rootsift": RootSIFT})


def get_extractor(name: str, conf: dict | None = None) -> Extractor:
    """An extractor instance by name; unknown names fail with the valid list."""
    return EXTRACTORS.get(name)(conf or {})


__all__ = ["EXTRACTORS", "Extractor", "Features", "get_extractor"]
