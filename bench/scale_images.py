"""`python -m bench.run scale --images 10000,30000,100000`: how cost grows with the database.

For each size N: the 250-place synthetic city's database plus N - 250 distractors (augmented crops of
another rendered city's images: random crop, flip, rotation, colour, 320 px; each a distinct image with
its own features, placed 50 km away so they are never positives), indexed with the default pipeline and
word-only local features (`store_descriptors: false`). Reported per size: indexing time per stage,
bytes per image per component on disk, the service's resident memory after loading and after 1,000
queries, query p50/p95 per stage, and R@1 of the city's real queries with the distractors present.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
from tqdm import tqdm

from vpr import config, geo
from vpr.datasets import load_dataset
from vpr.evaluation import memory_report
from vpr.index import Index, build

CITY = (250, 100)  # places, seed: the real queries
POOL = (500, 7)  # the rendered city the distractors are cut from (both traverses: 1,000 images)
SIDE = 320
DISTRACTOR_OFFSET_DEG = 0.45  # ~50 km north of the city: never within a query's positive radius


def _distractors(pool: list[Path], n: int, folder: Path) -> list[Path]:
    """n distinct augmented images (cached), deterministic per index."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"d{i:06d}.jpg" for i in range(n)]
    todo = [i for i, p in enumerate(paths) if not p.is_file()]
    cache: dict[int, np.ndarray] = {}
    for i in tqdm(todo, desc="distractors", unit="img", disable=not todo):
        rng = np.random.default_rng(i)
        j = i % len(pool)
        src = cache.setdefault(j, cv2.imread(str(pool[j])))
        h, w = src.shape[:2]
        f = rng.uniform(0.45, 0.9)
        ch, cw = int(h * f), int(w * f * rng.uniform(0.85, 1.15))
        cw = min(cw, w)
        y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
        img = src[y : y + ch, x : x + cw]
        if rng.random() < 0.5:
            img = img[:, ::-1]
        m = cv2.getRotationMatrix2D((cw / 2, ch / 2), rng.uniform(-12, 12), rng.uniform(1.0, 1.2))
        img = cv2.warpAffine(img, m, (cw, ch), borderMode=cv2.BORDER_REFLECT)
        img = np.clip(img * rng.uniform(0.6, 1.3, 3) + rng.uniform(-25, 25), 0, 255).astype(np.uint8)
        s = SIDE / max(img.shape[:2])
        img = cv2.resize(
            img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA
        )
        cv2.imwrite(str(paths[i]), img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return paths


def _manifest(city_db, distractors: list[Path], path: Path) -> Path:
    lat0, lon0 = city_db[0].lat, city_db[0].lon
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "lat", "lon", "role"])
        for im in city_db:
            w.writerow([str(Path(im.path).resolve()), im.lat, im.lon, "db"])
        for i, p in enumerate(distractors):
            w.writerow(
                [
                    str(p.resolve()),
                    lat0 + DISTRACTOR_OFFSET_DEG + 1e-5 * (i % 1000),
                    lon0 + 1e-5 * (i // 1000),
                    "db",
                ]
            )
    return path


def hit(q, lat: float | None, lon: float | None) -> bool:
    """Whether an answer at (lat, lon) (None: no answer) is within 25 m of query q: R@1's positive."""
    return lat is not None and geo.haversine_m(q.lat, q.lon, lat, lon) <= 25


def _rss_mb(pid: int) -> dict[str, int]:
    """Resident memory of a process (MB): total, anonymous (the heap: what the database costs in RAM)
    and file-backed (pages of the memory-mapped index files, which the kernel may drop)."""
    fields = {"VmRSS": "rss", "RssAnon": "anon", "RssFile": "file"}
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key = line.split(":")[0]
        if key in fields:
            out[fields[key]] = round(int(line.split()[1]) / 1024)
    return out


def _serve_and_query(idx: Path, queries, n_queries: int, ready_s: float = 60.0) -> dict:
    """A real `vpr serve` of idx (ready within ready_s): seconds to ready, RSS after loading and after
    n_queries HTTP queries (the queries in turn), per-stage p50/p95 of its timings, R@1 of the first pass."""
    from service.process import Server

    t0 = time.perf_counter()
    server = Server(idx, ready_s=ready_s)
    ready = time.perf_counter() - t0
    try:
        rss_loaded = _rss_mb(server.proc.pid)
        stages: dict[str, list[float]] = {}
        hits, client = [], httpx.Client(timeout=120)
        blobs = [q.path.read_bytes() for q in queries]
        for i in tqdm(range(n_queries), desc="queries", unit="q"):
            q = queries[i % len(queries)]
            answer = client.post(server.url + "/v1/query", files={"image": ("q.jpg", blobs[i % len(blobs)])})
            answer.raise_for_status()
            out = answer.json()
            for stage, ms in out["timings_ms"].items():
                stages.setdefault(stage, []).append(ms)
            if i < len(queries):
                best = out["matches"][0] if out["matches"] else {"lat": None, "lon": None}
                hits.append(hit(q, best["lat"], best["lon"]))
        rss_after = _rss_mb(server.proc.pid)
    finally:
        server.stop()
    pct = {
        k: {"p50": round(float(np.percentile(v, 50)), 1), "p95": round(float(np.percentile(v, 95)), 1)}
        for k, v in stages.items()
    }
    return {
        "ready_s": round(ready, 1),
        "rss_mb_loaded": rss_loaded["rss"],
        "rss_mb_after_queries": rss_after["rss"],
        "rss_detail_mb": {"loaded": rss_loaded, "after_queries": rss_after},
        "latency_ms": pct,
        "recall_at_1": round(float(np.mean(hits)), 3),
    }


def bench_scale_images(args) -> dict:
    from .speed import _city

    work = Path(args.work)
    city = load_dataset(_city(*CITY, work))
    pool = load_dataset(_city(*POOL, work))
    pool_paths = [im.path for im in pool.database + pool.queries]
    conf = config.resolve("default", {"local": {"store_descriptors": False}})
    results = {}
    for n in [int(x) for x in args.images.split(",")]:
        distractors = _distractors(pool_paths, n - len(city.database), work / "distractors")
        manifest = _manifest(city.database, distractors, work / f"scale_{n}.csv")
        idx = work / f"scale_{n}.idx"
        t0 = time.perf_counter()
        if not (idx / "CURRENT").is_file():
            build.main(conf, load_dataset(manifest), idx)
        with Index.load(idx) as index:
            manifest_json = index.manifest
            mem = memory_report(index)
            if len(index) != n:
                raise SystemExit(f"{idx}: {len(index)} images indexed, not {n} (unreadable files?)")
        r = {
            "images": n,
            "index_seconds": manifest_json.get("build_seconds"),
            "index_wall_s": round(time.perf_counter() - t0, 1),
            "bytes_per_image": {
                **mem["bytes_per_image"],
                "total": round(sum(mem["bytes_per_image"].values())),
            },
            **_serve_and_query(idx, city.queries, args.queries),
        }
        results[n] = r
        print(json.dumps({n: r}), flush=True)
    results = {int(n): r for n, r in results.items()}
    results["extrapolated"] = _extrapolate(results)
    (work / "scale_images.json").write_text(json.dumps(results, indent=2))
    _table(results)
    return results


def _extrapolate(results: dict) -> dict:
    """1M and 10M images from the per-image costs measured at the largest size (extrapolated, not
    measured): faiss's auto index is IVF-PQ from 50k images on, so its regime is the one that grows.
    Disk and indexing time scale with N; the heap (anonymous RSS) by the in-RAM codes only (the IVF-PQ
    codes and the image table's page cache; vectors, inverted file and local features are memory-mapped,
    their pages reclaimable page cache)."""
    n1, r1 = max(results.items())
    disk_per_image = r1["bytes_per_image"]["total"] - r1["bytes_per_image"].get("vocab", 0)
    index_s_per_image = sum((r1["index_seconds"] or {}).values()) / n1
    anon = r1["rss_detail_mb"]["after_queries"]["anon"]
    in_ram_per_image = r1["bytes_per_image"].get("ann_index", 0)
    out = {"from": n1}
    for n in (1_000_000, 10_000_000):
        out[n] = {
            "disk_gb": round(disk_per_image * n / 1e9, 1),
            "heap_mb": round(anon + in_ram_per_image * (n - n1) / 2**20),
            "index_core_hours": round(index_s_per_image * n * 2 / 3600, 1),
        }
    return out


def _table(results: dict) -> None:
    stages = ["decode", "extract", "encode", "learned", "shortlist", "rerank", "total"]
    print(
        "| images | index s (extract / vocab / encode / write / faiss) | bytes/image | RSS MB loaded / after | "
        + " | ".join(f"{s} p50/p95" for s in stages)
        + " | R@1 |"
    )
    print("|---" * (5 + len(stages)) + "|")
    for n, r in results.items():
        if n == "extrapolated":
            continue
        t = r["index_seconds"] or {}
        b = r["bytes_per_image"]
        lat = r["latency_ms"]
        print(
            f"| {int(n):,} | {' / '.join(f'{v:.0f}' for v in t.values())} | {b.get('total', 0):,.0f} | "
            f"{r['rss_mb_loaded']} / {r['rss_mb_after_queries']} (anon {r['rss_detail_mb']['after_queries']['anon']}) | "
            + " | ".join(f"{lat[s]['p50']} / {lat[s]['p95']}" if s in lat else "-" for s in stages)
            + f" | {r['recall_at_1']:.3f} |"
        )
    if "extrapolated" in results:
        print(json.dumps({"extrapolated (linear in N, not measured)": results["extrapolated"]}, indent=1))
