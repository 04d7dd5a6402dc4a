"""Scale-out benchmark: indexing on the local engine vs Ray, and the faiss vs the Milvus (Lite) backend.

Builds the same synthetic city three times (local + faiss, ray + faiss, local + milvus), then times the
shortlist searches of each backend on the city's queries and measures what a database image costs in
each place, and turns that into a sizing estimate for 10M and 100M images.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from vpr import config
from vpr.datasets import load_dataset
from vpr.datasets.base import Dataset
from vpr.evaluation import memory_report
from vpr.images import read_gray
from vpr.index import Index, build
from vpr.retrieval import Retriever


def _folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _build(db: Dataset, out: Path, **kw) -> float:
    shutil.rmtree(out, ignore_errors=True)
    overrides = {"backend": kw.pop("backend")} if "backend" in kw else {}
    t0 = time.perf_counter()
    build.main(config.resolve("default", overrides), db, out, **kw)
    return time.perf_counter() - t0


def _latency(index_dir: Path, queries: list[Path]) -> dict:
    out: dict[str, list] = {}
    with Index.load(index_dir) as index:
        r = Retriever(index)
        for q in queries:
            qf, _ = r.encode(read_gray(q))
            for method in ("bovw", "vlad", "fused"):
                t0 = time.perf_counter()
                r.shortlist(qf, method, 50)
                out.setdefault(method, []).append((time.perf_counter() - t0) * 1e3)
            row = index.row(0)
            t0 = time.perf_counter()
            r.shortlist(qf, "vlad", 50, prior=(row["lat"], row["lon"], 200.0))
            out.setdefault("vlad_with_prior", []).append((time.perf_counter() - t0) * 1e3)
    return {k: round(float(np.percentile(v, 50)), 2) for k, v in out.items()}


def sizing(bytes_per_image: dict[str, float], images_per_s_per_core: float) -> dict:
    """Memory, disk and machine-hours for 10M and 100M images, from measured per-image costs."""
    out = {}
    for n in (10_000_000, 100_000_000):
        hours = n / images_per_s_per_core / 3600
        out[f"{n // 1_000_000}M"] = {
            "milvus_dense_GB": round(n * bytes_per_image["milvus_dense"] / 1e9, 1),
            "milvus_sparse_bovw_GB": round(n * bytes_per_image["milvus_sparse"] / 1e9, 1),
            "local_features_words_only_GB": round(n * bytes_per_image["local_words_only"] / 1e9, 1),
            "local_features_with_descriptors_GB": round(n * bytes_per_image["local"] / 1e9, 1),
            "indexing_core_hours": round(hours, 0),
            "indexing_hours_on_10x32_cores": round(hours / 320, 1),
        }
    return out


def bench_scale(args) -> dict:
    from .speed import _city

    city = _city(args.places, args.seed, Path(args.work))
    ds = load_dataset(city)
    db = Dataset(ds.name, ds.format, ds.root, ds.database + ds.queries)
    n = len(db.database)
    work = Path(args.work) / f"scale_{n}"
    times = {
        "local_faiss": _build(db, work / "local", engine="local"),
        "ray_faiss": _build(db, work / "ray", engine="ray"),
        "local_milvus": _build(db, work / "milvus", backend="milvus"),
    }
    with Index.load(work / "local") as a, Index.load(work / "ray") as b:
        same = list(a.images) == list(b.images) and np.allclose(
            a.vectors("vlad"), b.vectors("vlad"), atol=1e-5
        )
        mem = memory_report(a)["bytes_per_image"]
        keypoints = a.manifest["counts"]["keypoints"] / n
    queries = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[: args.queries]
    lat = {"faiss": _latency(work / "local", queries), "milvus": _latency(work / "milvus", queries)}
    milvus_bytes = _folder_bytes(work / "milvus" / "milvus.db") / n
    dense = 4 * 256 + 8  # VLAD 256-d float32 + id; HNSW links add ~M * 2 * 4 bytes above FLAT
    per_image = {
        "milvus_total_measured": round(milvus_bytes, 1),
        "milvus_dense": dense + 32 * 2 * 4,
        "milvus_sparse": round(milvus_bytes - dense, 1),
        "local": mem["local"],
        "local_words_only": round(keypoints * (16 + 4), 1),  # keypoints + word ids, no descriptors
    }
    per_core = n / times["local_faiss"] / (args.cores or 2)
    return {
        "images": n,
        "wall_s": {k: round(v, 1) for k, v in times.items()},
        "images_per_s": {k: round(n / v, 2) for k, v in times.items()},
        "ray_equals_local": bool(same),
        "shortlist_p50_ms": lat,
        "bytes_per_image": per_image,
        "sizing": sizing(per_image, per_core),
    }
