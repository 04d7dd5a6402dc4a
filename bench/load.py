"""Load benchmark of the HTTP service: `python -m bench.load INDEX QUERY_DIR [--clients 1,8,32]`.

Starts `vpr serve INDEX` on loopback, sends a bounded number of queries from N concurrent asyncio
clients (httpx) for each N, and prints p50/p95/p99 latency, throughput and error counts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from pathlib import Path

import httpx
import numpy as np

from service.process import Server


async def _run(url: str, files: list[bytes], clients: int, total: int) -> dict:
    lat, codes = [], {}
    counter = iter(range(total))

    async def worker(client: httpx.AsyncClient):
        for i in counter:
            t0 = time.perf_counter()
            r = await client.post(url + "/v1/query", files={"image": ("q.jpg", files[i % len(files)])})
            lat.append((time.perf_counter() - t0) * 1e3)
            codes[r.status_code] = codes.get(r.status_code, 0) + 1

    async with httpx.AsyncClient(timeout=300) as client:
        t0 = time.perf_counter()
        await asyncio.gather(*(worker(client) for _ in range(clients)))
        wall = time.perf_counter() - t0
    a = np.array(lat)
    return {
        "clients": clients,
        "requests": total,
        "status": codes,
        "throughput_qps": round(total / wall, 2),
        "latency_ms": {p: round(float(np.percentile(a, int(p[1:]))), 1) for p in ("p50", "p95", "p99")},
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.load", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("index")
    parser.add_argument("queries", help="folder of query images")
    parser.add_argument("--clients", default="1,8,32")
    parser.add_argument("--requests", type=int, default=64, help="requests per concurrency level")
    args = parser.parse_args()
    files = [p.read_bytes() for p in sorted(Path(args.queries).rglob("*.jpg"))[:200]]
    server = Server(Path(args.index), env={"VPR_MAX_QUEUE": "256"})
    try:
        out = [
            asyncio.run(_run(server.url, files, int(c), max(args.requests, int(c))))
            for c in args.clients.split(",")
        ]
    finally:
        server.stop()
    print(json.dumps({"load": out}, indent=2))


if __name__ == "__main__":
    main()
