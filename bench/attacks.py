"""`python -m bench.run attacks INDEX`: normal queries while hostile clients attack a live `vpr serve`
(issue 54 items 4-5), each attack for a fixed time:

- slow bodies: N connections (default 66: the old admission limit, 2 slots + 64 queued) that send a
  valid multipart preamble to /v1/query and then one byte every 5 s, reconnecting after each answer;
- inflate bombs: 2 clients posting, again and again, a PNG declared 64 x 64 whose IDAT inflates to many
  times that (19.8 MB inflating to ~19 GB in the issue; --bomb-mb sets the upload).

A client sends normal queries one after another throughout; the table gives their status codes and
p50 / p99 latency, against the same queries with no attack, and what the attackers got back.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import zlib
from pathlib import Path

import numpy as np

from service.process import Server

PREAMBLE = (
    "POST /v1/query HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
    'Content-Length: 1000000\r\n\r\n--b\r\nContent-Disposition: form-data; name="image"; filename="q.jpg"\r\n'
    "Content-Type: image/jpeg\r\n\r\n"
)


def bomb_png(upload_mb: float) -> bytes:
    """A PNG declared 64 x 64 (RGB, 8-bit) whose one IDAT is upload_mb of deflate that inflates ~1000x."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    z = zlib.compressobj(9)
    block = z.compress(b"\0" * (1 << 24))  # deflate of zeros: ~1 KB per MB
    parts, size = [], 0
    while size < upload_mb * 1e6:
        parts.append(block)
        size += len(block)
        block = z.compress(b"\0" * (1 << 24))
    parts.append(z.flush())
    ihdr = struct.pack(">IIBBBBB", 64, 64, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b"")


def _slow_client(port: int, stop: float, every_s: float, answers: list) -> None:
    while time.monotonic() < stop:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
                s.sendall(PREAMBLE.encode())
                s.settimeout(every_s)
                while time.monotonic() < stop:
                    try:
                        head = s.recv(64)
                        if not head:
                            break
                        answers.append(head.split(b"\r\n", 1)[0].decode(errors="replace"))
                        break
                    except TimeoutError:
                        s.sendall(b"x")
        except OSError:
            time.sleep(0.1)


def _bomber(url: str, png: bytes, stop: float, answers: list) -> None:
    import httpx

    while time.monotonic() < stop:
        t0 = time.monotonic()
        try:
            r = httpx.post(url + "/v1/query", files={"image": ("b.png", png)}, timeout=120)
            answers.append((r.status_code, time.monotonic() - t0))
        except httpx.HTTPError as exc:
            answers.append((type(exc).__name__, time.monotonic() - t0))


def _normal(url: str, photos: list[bytes], stop: float) -> tuple[list, list]:
    import httpx

    codes, times, i = [], [], 0
    while time.monotonic() < stop:
        t0 = time.monotonic()
        try:
            r = httpx.post(url + "/v1/query", files={"image": ("q.jpg", photos[i % len(photos)])}, timeout=60)
            codes.append(r.status_code)
        except httpx.HTTPError as exc:
            codes.append(type(exc).__name__)
        times.append((time.monotonic() - t0) * 1000)
        i += 1
    return codes, times


def _summary(codes: list, times: list) -> dict:
    ok = [t for c, t in zip(codes, times) if c == 200]
    return {
        "queries": len(codes),
        "answered_200": sum(c == 200 for c in codes),
        "other": sorted({str(c) for c in codes if c != 200}),
        "p50_ms": round(float(np.percentile(ok, 50)), 1) if ok else None,
        "p99_ms": round(float(np.percentile(ok, 99)), 1) if ok else None,
    }


def run_attacks(
    index: Path,
    photos: list[bytes],
    seconds: float,
    slow: int,
    bomb_mb: float,
    every_s: float = 5.0,
    server_args: tuple[str, ...] = (),
) -> dict:
    """Each phase's normal-query summary (and what its attackers got), on a fresh `vpr serve index`."""
    server = Server(index, *server_args)
    try:
        out = {"no attack": _phase(server.url, photos, seconds, None, 0, 0)[0]}
        trickle = lambda stop, got: _slow_client(server.port, stop, every_s, got)
        # the slow connections are open for a second before the normal client starts
        slow_out, got = _phase(server.url, photos, seconds, trickle, slow, every_s + 5, warmup_s=1.0)
        out[f"{slow} slow bodies"] = {**slow_out, "attackers_got": sorted(set(got))}
        png = bomb_png(bomb_mb)
        bomb = lambda stop, got: _bomber(server.url, png, stop, got)
        bomb_out, got = _phase(server.url, photos, seconds, bomb, 2, 130)
        shown = sorted({f"{c} in {t:.2f} s" if i < 3 else str(c) for i, (c, t) in enumerate(got)})[:6]
        slowest = round(max((t for _, t in got), default=0.0), 2)
        out[f"2 inflate bombs of {len(png) / 1e6:.1f} MB"] = {
            **bomb_out,
            "attackers_got": shown,
            "bombs_answered_max_s": slowest,
        }
    finally:
        server.stop()
    return out


def _phase(url: str, photos: list[bytes], seconds: float, attacker, count: int, join_s: float, warmup_s=0.0):
    """(the normal queries' summary, what the attackers got) of count attacker(stop, got) threads and
    the normal client together for seconds."""
    got: list = []
    stop = time.monotonic() + seconds
    threads = [threading.Thread(target=attacker, args=(stop, got), daemon=True) for _ in range(count)]
    for t in threads:
        t.start()
    time.sleep(warmup_s)
    summary = _summary(*_normal(url, photos, stop))
    for t in threads:
        t.join(join_s)
    return summary, got


def bench_attacks(args) -> dict:
    from .speed import query_paths

    photos = [p.read_bytes() for p in query_paths(args.queries, args.data)[:20]]
    res = run_attacks(Path(args.index), photos, args.seconds, args.slow, args.bomb_mb)
    print("| while | queries | 200 | other | p50 ms | p99 ms | the attackers got |")
    print("|---|---|---|---|---|---|---|")
    for name, r in res.items():
        got = ", ".join(map(str, r.get("attackers_got", []))) or "-"
        print(
            f"| {name} | {r['queries']} | {r['answered_200']} | {', '.join(r['other']) or '-'} | {r['p50_ms']} | {r['p99_ms']} | {got} |"
        )
    return res
