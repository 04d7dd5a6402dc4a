"""bench.query_xfeat: the query's XFeat at the index's own size re-ranks as the product does, and a smaller
one's keypoints land in the index's frame."""

import numpy as np

from bench.query_xfeat import query_xfeat_set, scaled
from vpr.datasets import load_dataset
from vpr.datasets.base import ground_truth
from vpr.features.xfeat import XFeatExtractor, mutual_matches
from vpr.images import read_image
from vpr.index import Index
from vpr.retrieval import Retriever

N = 10  # queries
FORCED = {"decisive_ratio": 100.0, "tiebreak": {"margin_sigma": 50.0}}  # the tie-break decides each


def test_the_index_size_column_is_the_products_answers_and_the_extractor_is_put_back(city_index, city):
    ds = load_dataset(city)
    with Index.load(city_index) as index:
        own = index.xfeat.extractor()
        row = query_xfeat_set(index, ds, 25.0, N, [1.0, 0.5], FORCED)
        assert index.xfeat.extractor() is own
        r = Retriever(index, FORCED)
        ids = index.ids_of(np.arange(len(index)))
        sub = type(ds)(ds.name, ds.format, ds.root, ds.database, ds.queries[:N], ds.place_tolerance)
        right = 0
        for q, pos in zip(ds.queries[:N], ground_truth(sub, 25.0)):
            qf, _ = r.encode(read_image(q.path))
            top = r.rerank(qf, r.shortlist(qf, "fused", 50), 50).matches[0].pos
            right += int(ids[top] in set(ids[pos].tolist()))
    assert row["columns"] == ["no re-rank", "query XFeat x1", "query XFeat x0.5"]
    assert row["cells"]["query XFeat x1"]["n"] == N
    assert round(row["cells"]["query XFeat x1"]["recall"] * N) == right
    assert set(row["extract_ms"]) == set(row["columns"][1:]) and all(
        v > 0 for v in row["extract_ms"].values()
    )


def test_a_smaller_query_extraction_has_its_keypoints_in_the_index_frame(city_index, city):
    """The same corners at half the size, matched to the index-size extraction: scaled into its frame they
    sit where it found them (no displacement); as extracted they would be half-way to the origin."""
    ds = load_dataset(city)
    img = read_image(ds.queries[0].path)
    with Index.load(city_index) as index:
        o = index.xfeat.options
        full = index.xfeat.extractor()
        half = XFeatExtractor(index.xfeat.folder / "model.onnx", o["long_side"] // 2, o["max_keypoints"])
        k_full, d_full = full(img)
        k_half, d_half = scaled(half, full)(img)
        k_raw, _ = half(img)
    w, h = full.frame_size(*img.shape[:2])
    assert d_half.dtype == np.int8 and len(k_half) == len(d_half) > 50
    assert k_half[:, 0].max() <= w - 1 and k_half[:, 1].max() <= h - 1 and k_half[:, 0].max() > 0.8 * w
    m = mutual_matches(d_half, d_full)
    in_place = {
        name: np.mean((np.abs(k_full[m[:, 1]] - k[m[:, 0]]) <= 3.0).all(1))
        for name, k in (("scaled", k_half), ("raw", k_raw))
    }
    assert in_place["scaled"] > 0.08 and in_place["raw"] < 0.02, in_place
