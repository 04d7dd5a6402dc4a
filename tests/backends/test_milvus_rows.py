"""vpr.backends.milvus_rows: the rows vpr stores in Milvus and the prior's filter expression."""

import math

import numpy as np
import pytest

from vpr.backends.milvus_rows import EMPTY_WORD, bbox_filter, milvus_row


def test_a_row_holds_every_kind_the_sparse_words_and_nullable_positions():
    row = milvus_row(7, (np.nan, 13.0), {"vlad": np.ones(3)}, np.array([4, 9]), np.array([0.6, 0.8]))
    assert row == {"id": 7, "vlad": [1.0, 1.0, 1.0], "bovw": {4: 0.6, 9: 0.8}, "lat": None, "lon": 13.0}
    empty = milvus_row(8, (55.0, 13.0), {}, np.zeros(0, np.int64), np.zeros(0))
    assert empty["bovw"] == {EMPTY_WORD: 1.0}  # Milvus refuses an empty sparse vector


@pytest.mark.parametrize(
    "prior, lon_terms",
    [
        ((55.0, 13.0, 1000.0), 1),
        ((10.0, 179.99, 5000.0), 2),  # across the antimeridian: two longitude ranges
        ((89.5, 0.0, 1000.0), 0),  # near the pole: latitude only
    ],
)
def test_the_filter_is_the_bounding_box(prior, lon_terms):
    expr = bbox_filter(prior)
    assert expr.startswith("lat >= ") and expr.count("lon >= ") == lon_terms
    # the expression is Python-evaluable with and/or: check it on points inside and far outside
    lat, lon, radius = prior

    def holds(la, lo):
        return eval(expr, {}, {"lat": la, "lon": lo})

    assert holds(lat, lon)
    dlat = math.degrees(2 * radius / 6371008.8)
    assert not holds(lat + dlat if lat + dlat <= 90 else lat - 2 * dlat, lon)
    if lon_terms:
        assert not holds(lat, ((lon + 90 + 180) % 360) - 180)
