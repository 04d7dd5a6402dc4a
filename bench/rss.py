"""`python -m bench.run rss INDEX QUERIES`: a live `vpr serve`'s resident memory over thousands of additions
(issue 54 item 8), with background compaction off (`--compact-after-changes 0`) and on (the default).

A copy of INDEX is served; `--clients` clients post flipped photos of QUERIES as additions until
`--additions` (default 1,500 and 5,000 as milestones of one run) are acknowledged, the server's RSS read
at each milestone after 20 queries; then the server is stopped, the index compacted (`vpr compact`) and
served again, and its RSS after the same 20 queries is the "same index compacted" row. Every
acknowledged addition is checked in the compacted index.
"""

from __future__ import annotations

import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2

from service.process import Server

from .uploads import _rss_mb


def _warm(url: str, photos: list[bytes], n: int = 20) -> None:
    import httpx

    for i in range(n):
        httpx.post(url + "/v1/query", files={"image": ("q.jpg", photos[i % len(photos)])}, timeout=60)


def _add_until(url: str, photos: list[bytes], k: int, target: int, added: list, failed: list, lock) -> None:
    """Client k's additions (flipped photos, positions a metre apart) until target are acknowledged."""
    import httpx

    n = 0
    while True:
        with lock:
            if len(added) >= target:
                return
        form = {"lat": f"{55.8 + 1e-5 * n:.6f}", "lon": "13.3"}
        data = photos[(k + n) % len(photos)]
        r = httpx.post(url + "/v1/images", files={"image": ("a.jpg", data)}, data=form, timeout=120)
        n += 1
        with lock:
            if r.status_code == 201:
                added.append(r.json()["id"])
            else:
                failed.append(r.status_code)


def _one_mode(
    index: Path, work: Path, photos: list[bytes], milestones: list[int], clients: int, compact: bool
) -> dict:
    import httpx

    from vpr.cli import main as cli
    from vpr.index import Index

    served = work / ("on" if compact else "off")
    shutil.rmtree(served, ignore_errors=True)
    shutil.copytree(index, served)
    server = Server(served, *(() if compact else ("--compact-after-changes", "0")))
    rows, added, lock, failed = {}, [], threading.Lock(), []
    try:
        _warm(server.url, photos)
        rows["0"] = round(_rss_mb(server.proc.pid), 1)
        t0 = time.monotonic()
        for target in milestones:
            with ThreadPoolExecutor(clients) as pool:
                jobs = [
                    pool.submit(_add_until, server.url, photos, k, target, added, failed, lock)
                    for k in range(clients)
                ]
                for job in jobs:
                    job.result()
            _warm(server.url, photos)
            rows[str(target)] = round(_rss_mb(server.proc.pid), 1)
            print(
                f"  compaction {'on' if compact else 'off'}: {len(added)} additions, RSS {rows[str(target)]} MB ({time.monotonic() - t0:.0f} s)",
                flush=True,
            )
        status = httpx.get(server.url + "/v1/admin/compact", timeout=10).json()
    finally:
        server.stop()
    assert cli(["compact", str(served)]) == 0
    server = Server(served)
    try:
        _warm(server.url, photos)
        rows["compacted"] = round(_rss_mb(server.proc.pid), 1)
    finally:
        server.stop()
    with Index.load(served) as loaded:
        missing = [i for i in added if loaded.get(i) is None]
    shutil.rmtree(served, ignore_errors=True)
    return {
        "rss_mb": rows,
        "compactions": status["compactions"],
        "failed": failed,
        "missing": len(missing),
        "added": len(added),
    }


def bench_rss(args) -> dict:
    from .speed import query_paths

    photos = [
        cv2.imencode(".jpg", cv2.flip(cv2.imread(str(p)), 1))[1].tobytes()
        for p in query_paths(args.queries, args.data)[:30]
    ]
    milestones = sorted(int(x) for x in args.additions.split(","))
    work = Path(args.work) / "rss"
    work.mkdir(parents=True, exist_ok=True)
    res = {
        mode: _one_mode(Path(args.index), work, photos, milestones, args.clients, mode == "on")
        for mode in args.modes.split(",")
    }
    cols = ["0", *map(str, milestones), "compacted"]
    print(
        "| background compaction | "
        + " | ".join(f"RSS MB after {c}" if c.isdigit() else "the same, compacted" for c in cols)
        + " | compactions | acknowledged additions missing |"
    )
    print("|---" * (len(cols) + 3) + "|")
    for mode, r in res.items():
        cells = " | ".join(str(r["rss_mb"].get(c, "-")) for c in cols)
        print(f"| {mode} | {cells} | {r['compactions']} | {r['missing']} of {r['added']} |")
    return res
