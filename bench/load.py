"""Load benchmark of the HTTP service: `python -m bench.load INDEX QUERY_DIR [--clients 1,8,32]`.

Starts `vpr serve INDEX` on loopback, sends a bounded number of queries from N concurrent asyncio
clients (httpx) for each N, and prints p50/p95/p99 latency, throughput, error counts and the CPU time
the server spent per query (from /proc). The machine's capacity is cores / CPU-seconds per query of
the single-client run, measured in the same run; each level's throughput is reported against it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import time
from pathlib import Path

import httpx
import numpy as np

from service.process import Server
from vpr.datasets.exif import list_images


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process and all its threads so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _run(url: str, files: list[bytes], clients: int, total: int) -> dict:
    lat, codes = [], {}
    counter = iter(range(total))

    async def worker(client: httpx.AsyncClient):
        for i in counter:
            t0 = time.perf_counter()
            r = await client.post(url + "/v1/query", files={"image": ("q.jpg", files[i % len(files)])})
            lat.append((time.perf_counter() - t0) * 1e3)
            codes[r.status_code] = codes.get(r.status_code, 0) + 1

    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(timeout=300, limits=limits) as client:
        t0 = time.perf_counter()
        await asyncio.gather(*(worker(client) for _ in range(clients)))
        wall = time.perf_counter() - t0
    a = np.array(lat)
    return {
        "clients": clients,
        "requests": total,
        "status": codes,
        "errors": sum(n for code, n in codes.items() if code != 200),
        "wall_s": wall,
        "throughput_qps": round(total / wall, 2),
        "latency_ms": {p: round(float(np.percentile(a, int(p[1:]))), 1) for p in ("p50", "p95", "p99")},
    }


def measure(server: Server, files: list[bytes], levels: list[int], requests: int, cores: int) -> list[dict]:
    """One row per concurrency level; the first level (1 client) gives the capacity of the others."""
    asyncio.run(_run(server.url, files, 1, min(8, len(files))))  # warm-up: lazy sessions, page cache
    out, capacity = [], None
    for clients in levels:
        cpu0, client0 = cpu_seconds(server.proc.pid), time.process_time()
        row = asyncio.run(_run(server.url, files, clients, max(requests, clients)))
        cpu = cpu_seconds(server.proc.pid) - cpu0
        row["server_cpu_s_per_query"] = round(cpu / row["requests"], 4)
        row["client_cpu_s_per_query"] = round((time.process_time() - client0) / row["requests"], 4)
        row["server_busy_cores"] = round(cpu / row.pop("wall_s"), 2)
        if capacity is None:
            capacity = cores / row["server_cpu_s_per_query"]
        row["capacity_qps"] = round(capacity, 2)
        row["of_capacity"] = round(row["throughput_qps"] / capacity, 3)
        out.append(row)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.load", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("index")
    parser.add_argument("queries", help="folder of query images")
    parser.add_argument("--clients", default="1,8,32", help="concurrency levels; the first should be 1")
    parser.add_argument(
        "--requests",
        type=int,
        default=128,
        help="requests per concurrency level (default 128: the ramp up and down of 32 clients is a small part)",
    )
    parser.add_argument("--cores", type=int, default=os.cpu_count(), help="cores of the machine")
    args = parser.parse_args()
    paths = list_images(Path(args.queries))[:200]
    if not paths:
        parser.error(f"no images in {args.queries}")
    files = [p.read_bytes() for p in paths]
    levels = [int(c) for c in args.clients.split(",")]
    server = Server(Path(args.index), env={"VPR_MAX_QUEUE": "256"})
    try:
        out = measure(server, files, levels, args.requests, args.cores)
    finally:
        server.stop()
    print(json.dumps({"cores": args.cores, "load": out}, indent=2))


if __name__ == "__main__":
    main()
