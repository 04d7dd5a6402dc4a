"""Local feature extractors, looked up by name."""

from __future__ import annotations

from .base import Extractor, Features
from .sift import RootSIFT

EXTRACTORS: dict[str, type[Extractor]] = {"rootsift": RootSIFT}


def get_extractor(name: str, conf: dict | None = None) -> Extractor:
    """An extractor instance by name; unknown names fail with the valid list."""
    if name not in EXTRACTORS:
        from ..errors import ConfigError

        raise ConfigError(f"unsupported features: {name!r} not in {{{','.join(EXTRACTORS)}}}")
    return EXTRACTORS[name](conf or {})


__all__ = ["EXTRACTORS", "Extractor", "Features", "get_extractor"]
