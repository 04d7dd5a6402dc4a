"""`python -m bench.run compaction`: `vpr serve` under 8 query clients and 1 adding client for minutes,
compacting itself in the background after every `--every` changes.

The index is a rendered city's default index (`--places`); the adding client posts flipped photos of its
queries at positions near the originals, one after another; the query clients ask the city's queries in
a loop. A poller reads GET /v1/admin/compact twice a second, so each query is known to have overlapped a
compaction or not. Reported: requests and errors (any answer but 200/201), query p50/p95/p99 overall and
during compactions, addition p50/p99, compactions and their seconds, the server's RSS idle after warm-up,
at the end of the load and idle after it, and whether every acknowledged addition is in the index afterwards (loaded fresh).
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from service.process import Server
from vpr import config
from vpr.datasets import load_dataset
from vpr.index import Index, build

from .speed import _city


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def _pct(a, q) -> float:
    return round(float(np.percentile(a, q)), 1) if len(a) else float("nan")


def bench_compaction(args) -> dict:
    work = Path(args.work)
    city = load_dataset(_city(args.places, 100, work))
    base = work / f"compaction_base_{args.places}.idx"
    if not (base / "CURRENT").is_file():
        build.main(config.resolve("default"), city, base)
    idx = work / "compaction.idx"
    shutil.rmtree(idx, ignore_errors=True)
    shutil.copytree(base, idx)
    queries = [q.path.read_bytes() for q in city.queries]
    photos = [cv2.imencode(".jpg", cv2.flip(cv2.imread(str(q.path)), 1))[1].tobytes() for q in city.queries]
    server = Server(idx, "--compact-after-changes", str(args.every), "--max-queue", "64")
    stop = time.monotonic() + args.seconds
    compacting: list[tuple[float, float]] = []  # (start, end) of each compaction seen by the poller
    queries_done: list[tuple[float, float, int]] = []  # (start, ms, status)
    adds: list[tuple[float, int]] = []
    acknowledged: list[int] = []
    lock = threading.Lock()

    def query_client(k: int) -> None:
        with httpx.Client(timeout=120) as c:
            i = k
            while time.monotonic() < stop:
                t0 = time.monotonic()
                r = c.post(server.url + "/v1/query", files={"image": ("q.jpg", queries[i % len(queries)])})
                with lock:
                    queries_done.append((t0, (time.monotonic() - t0) * 1e3, r.status_code))
                i += 8

    def add_client() -> None:
        with httpx.Client(timeout=120) as c:
            i = 0
            while time.monotonic() < stop:
                q = city.queries[i % len(city.queries)]
                form = {"lat": f"{q.lat + 1e-5:.7f}", "lon": f"{q.lon:.7f}", "name": f"added{i}.jpg"}
                t0 = time.monotonic()
                r = c.post(
                    server.url + "/v1/images", files={"image": ("a.jpg", photos[i % len(photos)])}, data=form
                )
                adds.append(((time.monotonic() - t0) * 1e3, r.status_code))
                if r.status_code == 201:
                    acknowledged.append(r.json()["id"])
                i += 1

    def poller() -> None:
        started = None
        with httpx.Client(timeout=30) as c:
            while time.monotonic() < stop + 5:
                running = c.get(server.url + "/v1/admin/compact").json()["running"]
                now = time.monotonic()
                if running and started is None:
                    started = now
                elif not running and started is not None:
                    compacting.append((started, now))
                    started = None
                time.sleep(0.5)
            if started is not None:
                compacting.append((started, time.monotonic()))

    try:
        with httpx.Client(timeout=120) as c:  # warm-up: the first queries load what queries need
            for q in queries[:8]:
                c.post(server.url + "/v1/query", files={"image": ("q.jpg", q)})
        time.sleep(3)  # idle: the server hands back what the burst took (service.memory)
        rss_before = _rss_mb(server.proc.pid)
        threads = [threading.Thread(target=query_client, args=(k,)) for k in range(8)]
        threads += [threading.Thread(target=add_client), threading.Thread(target=poller)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        rss_peak_end = _rss_mb(server.proc.pid)
        time.sleep(3)
        rss_after = _rss_mb(server.proc.pid)
        with httpx.Client(timeout=30) as c:
            status = c.get(server.url + "/v1/admin/compact").json()
    finally:
        server.stop()
    with Index.load(idx) as index:
        missing = [i for i in acknowledged if index.get(i) is None]
        version = index.version

    def during(t0: float, ms: float) -> bool:
        return any(a <= t0 + ms / 1e3 and t0 <= b for a, b in compacting)

    q_ms = [ms for _, ms, _ in queries_done]
    q_during = [ms for t0, ms, _ in queries_done if during(t0, ms)]
    out = {
        "seconds": args.seconds,
        "compact_after_changes": args.every,
        "queries": len(queries_done),
        "query_errors": sum(s != 200 for _, _, s in queries_done),
        "additions": len(adds),
        "addition_errors": sum(s != 201 for _, s in adds),
        "compactions": status["compactions"],
        "compaction_seconds": [round(b - a, 1) for a, b in compacting],
        "final_version": version,
        "query_ms": {"p50": _pct(q_ms, 50), "p95": _pct(q_ms, 95), "p99": _pct(q_ms, 99)},
        "query_ms_during_compaction": {
            "n": len(q_during),
            "p50": _pct(q_during, 50),
            "p95": _pct(q_during, 95),
            "p99": _pct(q_during, 99),
        },
        "addition_ms": {"p50": _pct([a for a, _ in adds], 50), "p99": _pct([a for a, _ in adds], 99)},
        "rss_mb": {"idle_after_warmup": rss_before, "end_of_load": rss_peak_end, "idle_after": rss_after},
        "acknowledged_additions": len(acknowledged),
        "acknowledged_missing_after": len(missing),
    }
    (work / "compaction.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))
    return out
