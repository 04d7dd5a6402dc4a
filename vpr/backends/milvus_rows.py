"""What vpr stores in a Milvus collection and asks of it: one row per image (dense vectors per kind,
the sparse BoVW vector, lat/lon) and the lat/lon box filter of a position prior."""

from __future__ import annotations

import math

import numpy as np

from .. import geo
from ..search import Prior

EMPTY_WORD = 2**32 - 2  # Milvus rejects empty sparse vectors: an image without words gets this unused one


def sparse(words: np.ndarray, weights: np.ndarray) -> dict[int, float]:
    return dict(zip(words.tolist(), weights.tolist())) if len(words) else {EMPTY_WORD: 1.0}


def _value(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def bbox_filter(prior: Prior) -> str:
    """A Milvus filter on the lat/lon box around the prior circle (exact distances are checked after)."""
    (lo_lat, hi_lat), lons = geo.bounding_box(*prior)
    expr = f"lat >= {lo_lat!r} and lat <= {hi_lat!r}"
    if lons is None:
        return expr
    ranges = " or ".join(f"(lon >= {lo!r} and lon <= {hi!r})" for lo, hi in lons)
    return f"{expr} and ({ranges})"


def milvus_row(image_id: int, latlon, vecs: dict, words, weights) -> dict:
    return {
        "id": image_id,
        **{k: np.asarray(v, np.float32).tolist() for k, v in vecs.items()},
        "bovw": sparse(np.asarray(words), np.asarray(weights)),
        "lat": _value(latlon[0]),
        "lon": _value(latlon[1]),
    }
