"""What vpr stores in Milvus and asks of it: the collections (schema, creation, insertion), one row per
image (dense vectors per kind, the sparse BoVW vector, lat/lon) and the lat/lon box filter of a prior."""

from __future__ import annotations

import math
import re
import uuid
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import geo
from ..log import logger
from ..search import Prior

EMPTY_WORD = 2**32 - 2  # Milvus rejects empty sparse vectors: an image without words gets this unused one
# an unknown lat/lon on a Milvus without nullable fields (before 2.5): outside every prior's box
NO_POSITION = 1000.0


def sparse(words: np.ndarray, weights: np.ndarray) -> dict[int, float]:
    return dict(zip(words.tolist(), weights.tolist())) if len(words) else {EMPTY_WORD: 1.0}


def _value(x, nullable: bool = True) -> float | None:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return None if nullable else NO_POSITION
    return float(x)


def bbox_filter(prior: Prior) -> str:
    """A Milvus filter on the lat/lon box around the prior circle (exact distances are checked after)."""
    (lo_lat, hi_lat), lons = geo.bounding_box(*prior)
    expr = f"lat >= {lo_lat!r} and lat <= {hi_lat!r}"
    if lons is None:
        return expr
    ranges = " or ".join(f"(lon >= {lo!r} and lon <= {hi!r})" for lo, hi in lons)
    return f"{expr} and ({ranges})"


def milvus_row(image_id: int, latlon, vecs: dict, words, weights, with_bovw=True, nullable=True) -> dict:
    """One image's row; without the sparse BoVW field (a Milvus before 2.4: BoVW stays local), and with
    NO_POSITION for an unknown position where the fields cannot be null."""
    row = {
        "id": image_id,
        **{k: np.asarray(v, np.float32).tolist() for k, v in vecs.items()},
        "lat": _value(latlon[0], nullable),
        "lon": _value(latlon[1], nullable),
    }
    if with_bovw:
        row["bovw"] = sparse(np.asarray(words), np.asarray(weights))
    return row


def collection_schema(client, pymilvus, vectors: dict, kind_index: str, mconf: dict, caps):
    """The collection's schema (id, one dense field per kind, sparse BoVW where the server has sparse
    vectors, lat/lon) and index params."""
    dt = pymilvus.DataType
    schema = pymilvus.MilvusClient.create_schema(auto_id=False, enable_dynamic_field=False)
    schema.add_field("id", dt.INT64, is_primary=True)
    for kind, x in vectors.items():
        schema.add_field(kind, dt.FLOAT_VECTOR, dim=int(x.shape[1]))
    if caps.sparse:
        schema.add_field("bovw", dt.SPARSE_FLOAT_VECTOR)
    for name in ("lat", "lon"):
        schema.add_field(name, dt.DOUBLE, **({"nullable": True} if caps.nullable else {}))
    params = client.prepare_index_params()
    hnsw = {"M": mconf["hnsw_m"], "efConstruction": mconf["ef_construction"]}
    for kind in vectors:
        params.add_index(
            kind, index_type=kind_index, metric_type="IP", params=hnsw if kind_index == "HNSW" else {}
        )
    if caps.sparse:
        params.add_index("bovw", index_type="SPARSE_INVERTED_INDEX", metric_type="IP")
    return schema, params


def collection_name(index_dir: Path) -> str:
    slug = re.sub(r"[^0-9a-zA-Z_]", "_", Path(index_dir).resolve().name)[:150] or "index"
    return f"vpr_{slug}_{uuid.uuid4().hex[:8]}"


def create_collections(client, pymilvus, spec: dict, created: list, ids, latlon, vectors, bovw) -> dict:
    """Create and fill the collections of a new version; {kind: collection}. One collection for all
    kinds, or one per kind (`NAME_KIND`) on a Milvus with one vector field per collection (2.3);
    spec: name, index (FLAT/HNSW), conf (the milvus options), caps (the server's Capabilities). Each
    collection is appended to created as soon as it exists (the caller drops them on failure)."""
    name, caps = spec["name"], spec["caps"]
    layout = {k: name if caps.multi_vector else f"{name}_{k}" for k in vectors}
    for cname in sorted(set(layout.values())):
        sub = {k: x for k, x in vectors.items() if layout[k] == cname}
        schema, params = collection_schema(client, pymilvus, sub, spec["index"], spec["conf"], caps)
        client.create_collection(cname, schema=schema, index_params=params, consistency_level="Session")
        created.append(cname)
        logger.info("created Milvus collection %r (%s, %d images)", cname, spec["index"], len(ids))
        flags = {"with_bovw": caps.sparse, "nullable": caps.nullable}
        insert_rows(client, cname, int(spec["conf"]["batch"]), ids, latlon, sub, bovw, flags)
    return layout


def insert_rows(client, name: str, batch: int, ids, latlon, vectors: dict, bovw, flags) -> None:
    """Insert every image's row in batches (bovw, an iterable of (words, weights), is read only when the
    collection holds it: it may be a generator another collection must not exhaust)."""
    n, rows = len(ids), []
    words = iter(bovw) if flags["with_bovw"] else None
    with tqdm(total=n, desc="milvus insert", unit="img") as bar:
        for i in range(n):
            w, weights = next(words) if words is not None else (None, None)
            vecs = {k: x[i] for k, x in vectors.items()}
            rows.append(milvus_row(int(ids[i]), latlon[i], vecs, w, weights, **flags))
            if len(rows) == batch or i == n - 1:
                client.insert(name, rows)
                bar.update(len(rows))
                rows = []
    client.flush(name)
