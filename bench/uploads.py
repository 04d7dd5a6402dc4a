"""`python -m bench.run uploads INDEX`: peak memory of a live `vpr serve` under concurrent large uploads.

Starts the server on loopback, sends N concurrent queries of one large but small-to-upload PNG (a
6300 x 6300 gradient, ~40 Mpx, under the default pixel cap), samples the server's resident memory every
20 ms, and reports the peak with the answers' status codes. Decoding is bounded by the compute slots
(VPR_MAX_CONCURRENCY), so the peak should not grow with N.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from service.process import Server


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def bench_uploads(args) -> dict:
    import httpx

    side = args.side
    ramp = np.linspace(0, 255, side, dtype=np.float32)
    img = np.stack([np.add.outer(ramp, ramp) / 2] * 3, axis=2).astype(np.uint8)
    png = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()
    server = Server(Path(args.index))  # started and ready
    proc, url = server.proc, server.url
    storms = []
    try:
        idle = _rss_mb(proc.pid)
        for _ in range(args.storms):  # does memory come back after each, or climb storm by storm?
            storms.append(_storm(url, png, args.clients, lambda: _rss_mb(proc.pid), httpx))
            time.sleep(2.0)
            storms[-1]["idle_after_rss_mb"] = round(_rss_mb(proc.pid), 1)
    finally:
        server.stop()
    return {
        "clients": args.clients,
        "image": f"{side}x{side} PNG, {len(png) / 1024:.0f} KB upload, {side * side / 1e6:.1f} Mpx",
        "idle_rss_mb": round(idle, 1),
        "peak_rss_mb": max(s["peak_rss_mb"] for s in storms),
        "storms": storms,
    }


def _storm(url: str, png: bytes, clients: int, rss, httpx) -> dict:
    """clients concurrent queries of png: the peak resident memory while they run, their statuses."""
    peak, done = [rss()], threading.Event()

    def sample():
        while not done.is_set():
            peak.append(rss())
            time.sleep(0.02)

    sampler = threading.Thread(target=sample)
    sampler.start()
    t0 = time.perf_counter()

    def one(_):
        try:
            files = {"image": ("big.png", png)}
            return httpx.post(url + "/v1/query", files=files, timeout=300).status_code
        except httpx.HTTPError as exc:
            return type(exc).__name__

    with ThreadPoolExecutor(clients) as pool:
        codes = list(pool.map(one, range(clients)))
    wall = time.perf_counter() - t0
    done.set()
    sampler.join()
    statuses = {str(c): codes.count(c) for c in sorted(set(codes), key=str)}
    return {"peak_rss_mb": round(max(peak), 1), "statuses": statuses, "wall_s": round(wall, 1)}
