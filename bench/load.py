"""Load benchmark of the HTTP service: `python -m bench.load INDEX QUERIES [--clients 1,8,32]`.

Starts `vpr serve INDEX` on loopback, sends a bounded number of queries from N concurrent asyncio
clients (httpx) for each N, and prints p50/p95/p99 latency, throughput, error counts and the CPU time
the server spent per query (from /proc). The machine's capacity is cores / CPU-seconds per query of
the single-client level, measured in the same run; each level's throughput is reported against it.

The levels run in rounds, every other round in reverse (1, 8, 32, 32, 8, 1, 1, 8, 32, 32, 8, 1 with the
default 4 rounds), and each level's figures pool its rounds, so a machine whose speed drifts over minutes
(a shared host) slows the capacity and the load alike instead of deciding the ratio: with an even number
of rounds every level sits at the same mean place in the run, and a steady drift cancels out. Each
round's own ratio is printed too (of_capacity_by_round), and the machine's speed before and after
(bench.run's fixed product, ms).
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

from .results import cpu_calibration
from .run import _data_arg
from .speed import query_paths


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
    return {"clients": clients, "requests": total, "status": codes, "wall_s": wall, "latencies_ms": lat}


def pooled(runs: dict[int, list[dict]], cores: int) -> list[dict]:
    """One row per level from its rounds (each a _run result with the server's and the client's CPU
    seconds): totals over the rounds, the capacity from the first level's pooled CPU per query, and
    each round's ratio against that round's own first level."""
    first = next(iter(runs.values()))
    capacity = cores * sum(r["requests"] for r in first) / sum(r["server_cpu_s"] for r in first)
    first_cpu_per_query = [f["server_cpu_s"] / f["requests"] for f in first]  # each round's own
    out = []
    for clients, rows in runs.items():
        requests = sum(r["requests"] for r in rows)
        wall = sum(r["wall_s"] for r in rows)
        cpu = sum(r["server_cpu_s"] for r in rows)
        codes: dict[int, int] = {}
        for r in rows:
            for code, n in r["status"].items():
                codes[code] = codes.get(code, 0) + n
        a = np.concatenate([r["latencies_ms"] for r in rows])
        qps = requests / wall
        by_round = [r["requests"] / r["wall_s"] * c / cores for r, c in zip(rows, first_cpu_per_query)]
        out.append(
            {
                "clients": clients,
                "rounds": len(rows),
                "requests": requests,
                "status": codes,
                "errors": sum(n for code, n in codes.items() if code != 200),
                "throughput_qps": round(qps, 2),
                "latency_ms": {
                    p: round(float(np.percentile(a, int(p[1:]))), 1) for p in ("p50", "p95", "p99")
                },
                "server_cpu_s_per_query": round(cpu / requests, 4),
                "client_cpu_s_per_query": round(sum(r["client_cpu_s"] for r in rows) / requests, 4),
                "server_busy_cores": round(cpu / wall, 2),
                "capacity_qps": round(capacity, 2),
                "of_capacity": round(qps / capacity, 3),
                "of_capacity_by_round": [round(x, 3) for x in by_round],
            }
        )
    return out


def schedule(levels: list[int], rounds: int) -> list[int]:
    """The order the levels run in: rounds of all of them, every other round reversed (1, 8, 32, 32, 8,
    1, ...), so that over an even number of rounds each level's mean place in the run is the same."""
    return [c for r in range(rounds) for c in (levels if r % 2 == 0 else levels[::-1])]


def measure(
    server: Server, files: list[bytes], levels: list[int], requests: int, cores: int, rounds: int = 1
) -> list[dict]:
    """One row per concurrency level, its rounds interleaved with the other levels' (see pooled); the
    first level (1 client) gives the capacity of the others."""
    asyncio.run(_run(server.url, files, 1, min(8, len(files))))  # warm-up: lazy sessions, page cache
    runs: dict[int, list[dict]] = {clients: [] for clients in levels}
    for clients in schedule(levels, rounds):
        cpu0, client0 = cpu_seconds(server.proc.pid), time.process_time()
        row = asyncio.run(_run(server.url, files, clients, max(requests, clients)))
        row["server_cpu_s"] = cpu_seconds(server.proc.pid) - cpu0
        row["client_cpu_s"] = time.process_time() - client0
        runs[clients].append(row)
    return pooled(runs, cores)


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m bench.load", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("index")
    parser.add_argument(
        "queries",
        help="folder of query images, or one of bench.quality's sets (its queries, e.g. fordham_places)",
    )
    _data_arg(parser)
    parser.add_argument("--clients", default="1,8,32", help="concurrency levels; the first should be 1")
    parser.add_argument(
        "--requests",
        type=int,
        default=128,
        help="requests per level and round (default 128: the ramp up and down of 32 clients is a small part)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=4,
        help="rounds of all the levels, interleaved, every other one reversed (default 4: an even number "
        "cancels a steady drift of the machine); each level pools its rounds",
    )
    parser.add_argument("--cores", type=int, default=os.cpu_count(), help="cores of the machine")
    args = parser.parse_args()
    if args.rounds < 1 or args.requests < 1:
        parser.error("--rounds and --requests must be >= 1")
    try:
        levels = [int(c) for c in args.clients.split(",")]
    except ValueError:
        parser.error(f"--clients takes comma-separated integers, got {args.clients!r}")
    if min(levels) < 1 or len(set(levels)) != len(levels):
        parser.error(f"--clients takes distinct levels >= 1, got {args.clients!r}")
    if not Path(args.index).is_dir():
        parser.error(f"{args.index}: no such index directory")
    paths = query_paths(args.queries, args.data)[:200]
    if not paths:
        parser.error(f"no images in {args.queries}")
    files = [p.read_bytes() for p in paths]
    server = Server(Path(args.index), env={"VPR_MAX_QUEUE": "256"})
    try:
        before = cpu_calibration()
        out = measure(server, files, levels, args.requests, args.cores, args.rounds)
        after = cpu_calibration()
    finally:
        server.stop()
    print(
        json.dumps(
            {"cores": args.cores, "load": out, "calibration_ms_before_after": [before, after]}, indent=2
        )
    )


if __name__ == "__main__":
    main()
