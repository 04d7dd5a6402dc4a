"""`vpr serve` as a real process on loopback (service.process.Server): concurrency, overload, kill -9 durability, compaction, slow clients."""

import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import pytest

from service.process import Server
from tests.helpers import post_image, query_paths
from vpr.cli import main as cli
from vpr.index import Index


def test_32_concurrent_queries_all_answered(index_copy, city):
    server = Server(index_copy)
    try:
        paths = query_paths(city)[:32]

        def ask(i):
            r = httpx.post(
                server.url + "/v1/query", files={"image": ("q.jpg", paths[i].read_bytes())}, timeout=120
            )
            return r.status_code, r.json()["matches"][0]["id"] if r.status_code == 200 else None

        with ThreadPoolExecutor(32) as pool:
            results = list(pool.map(ask, range(32)))
        assert all(status == 200 for status, _ in results), results
        assert sum(top == i for i, (_, top) in enumerate(results)) >= 30
    finally:
        server.stop()


def test_overload_answers_503_not_a_collapse(index_copy, city):
    server = Server(index_copy, "--max-concurrency", "1", env={"VPR_MAX_QUEUE": "0"})
    try:
        data = query_paths(city)[0].read_bytes()
        with ThreadPoolExecutor(8) as pool:
            codes = list(
                pool.map(
                    lambda _: (
                        httpx.post(
                            server.url + "/v1/query", files={"image": ("q.jpg", data)}, timeout=120
                        ).status_code
                    ),
                    range(8),
                )
            )
        assert 200 in codes and 503 in codes and set(codes) <= {200, 503}, codes
        assert httpx.get(server.url + "/healthz").status_code == 200
    finally:
        server.stop()


def test_acknowledged_adds_survive_sigkill_and_compaction(index_copy, city):
    server = Server(index_copy)
    added = {}
    try:
        for i, path in enumerate(query_paths(city)[:5]):
            img = cv2.flip(cv2.imread(str(path)), 1)
            data = cv2.imencode(".jpg", img)[1].tobytes()
            r = post_image(server.url, data, f"new{i}.jpg", lat=str(55.8 + i * 1e-3))
            assert r.status_code == 201
            added[r.json()["id"]] = img
        assert httpx.delete(server.url + "/v1/images/0").status_code == 200
    finally:
        server.kill()  # no shutdown hook runs
    server = Server(index_copy)
    try:
        for image_id, img in added.items():
            assert httpx.get(f"{server.url}/v1/images/{image_id}").status_code == 200
        assert httpx.get(f"{server.url}/v1/images/0").status_code == 404
        first = next(iter(added))
        r = httpx.post(
            server.url + "/v1/query",
            files={"image": ("q.jpg", cv2.imencode(".jpg", added[first])[1].tobytes())},
            timeout=60,
        )
        assert r.json()["matches"][0]["id"] == first
        assert cli(["compact", str(index_copy)]) == 2  # refused while the server owns the live log
    finally:
        server.stop()
    # fold the log into a new version: same ids, same answers, empty log
    assert cli(["compact", str(index_copy)]) == 0
    index = Index.load(index_copy)
    assert (
        index.version == "v0002" and index.num_base == 44 and not index.live.rows and not index.live.removed
    )
    assert index.get(0) is None and index.get(first)["name"] == "new0.jpg"
    assert (index_copy / "live" / "wal.log").read_bytes() == b""
    assert index.next_id() == 45  # the removed id 0 and the added 40..44 are never handed out again


@pytest.mark.parametrize("background", [False, True], ids=["vpr-compact", "background-compaction"])
def test_random_kill9_during_concurrent_adds_deletes_and_compaction(index_copy, city, background):
    """Rounds of 3-way concurrent additions and deletions, `kill -9` at a random moment, restart, and
    a compaction between rounds (`vpr compact`, or the service's own in the background after every few
    changes, killed wherever it is): every acknowledged change is there, and nothing but what was in
    flight; no write is refused while the service compacts."""
    import random

    rng = random.Random(7)
    extra = ("--compact-after-changes", "4") if background else ("--compact-after-changes", "0")
    photos = [
        cv2.imencode(".jpg", cv2.flip(cv2.imread(str(p)), 1))[1].tobytes() for p in query_paths(city)[:6]
    ]
    added, removed = set(), set()  # acknowledged
    in_flight: set[int] = set()  # deletions sent when the server died (either outcome is correct)
    unexpected: list[tuple[int, int]] = []  # writes that did not answer 201/200 (id -1: an addition)
    versions = []
    for rnd in range(3):
        server = Server(index_copy, *extra)
        stop = time.time() + rng.uniform(2.0, 4.0)
        lock = threading.Lock()

        def worker(seed, server=server, stop=stop, lock=lock):
            local = random.Random(seed)
            while time.time() < stop:
                try:
                    # a deletion whose answer a kill cut off stays in flight for good: its image may or
                    # may not be gone, so it is never chosen again (a second try would see a 404)
                    if local.random() < 0.3 and added - removed - in_flight:
                        with lock:
                            victim = local.choice(sorted(added - removed - in_flight))
                            in_flight.add(victim)
                        r = httpx.delete(f"{server.url}/v1/images/{victim}", timeout=30)
                        with lock:
                            if r.status_code == 200:
                                removed.add(victim)
                            else:
                                unexpected.append((victim, r.status_code))
                            in_flight.discard(victim)
                    else:
                        r = post_image(server.url, local.choice(photos), "a.jpg", timeout=30)
                        with lock:
                            if r.status_code == 201:
                                added.add(r.json()["id"])
                            else:
                                unexpected.append((-1, r.status_code))
                except httpx.HTTPError:
                    return  # the server is gone

        with ThreadPoolExecutor(3) as pool:
            futures = [pool.submit(worker, rnd * 10 + i) for i in range(3)]
            time.sleep(max(0.0, stop - time.time()) * rng.uniform(0.5, 0.95))
            server.kill()
            for f in futures:
                f.result()
        index = Index.load(index_copy)
        live = {int(i) for i in added if index.get(i) is not None}
        assert live >= added - removed - in_flight, f"round {rnd}: acknowledged additions lost"
        assert not unexpected, f"round {rnd}: deletions of live images refused: {unexpected}"
        assert not {i for i in removed if index.get(i) is not None}, f"round {rnd}: deletions lost"
        present = {r["id"] for r in index.all_rows() if r["id"] >= 40 and index.get(r["id"]) is not None}
        # beyond the acknowledged ones, only additions in flight at a kill (one per worker) may exist
        assert len(present - added) <= 3 * (rnd + 1), f"round {rnd}: unexplained images"
        assert all(index.get(i) is not None for i in range(40))  # the published images are untouched
        versions.append(index.version)
        index.close()
        if rnd == 1 and not background:
            assert cli(["compact", str(index_copy)]) == 0
    assert added, "no addition was acknowledged at all"
    if background:  # the service compacted itself (kills landed wherever its compactions were)
        assert versions[-1] > "v0002", versions


def test_a_slow_upload_is_cut_off_with_408(index_copy):
    server = Server(index_copy, env={"VPR_BODY_TIMEOUT_S": "1"})
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            head = (
                "POST /v1/query HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                "Content-Length: 100000\r\n\r\n--b\r\n"
            )
            s.sendall(head.encode())  # then nothing more: a slowloris client
            t0 = time.time()
            answer = ""
            while "within" not in answer and (chunk := s.recv(4096)):
                answer += chunk.decode(errors="replace")
        assert answer.startswith("HTTP/1.1 408") and "not received within 1.0 s" in answer
        assert time.time() - t0 < 8
        assert httpx.get(server.url + "/healthz").status_code == 200
    finally:
        server.stop()


def test_a_client_that_never_finishes_its_headers_is_disconnected(index_copy):
    server = Server(index_copy, env={"VPR_HEADER_TIMEOUT_S": "1"})
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            t0 = time.time()
            closed = False
            for ch in "GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ":  # one byte every 0.2 s, never done
                try:
                    s.sendall(ch.encode())
                except OSError:
                    closed = True
                    break
                s.settimeout(0.2)
                try:
                    if s.recv(1) == b"":
                        closed = True
                        break
                except TimeoutError:
                    pass
            assert closed and time.time() - t0 < 5, "the slow client kept its connection"
        assert httpx.get(server.url + "/healthz").status_code == 200  # normal clients are fine
    finally:
        server.stop()


def test_slow_bodies_and_inflate_bombs_leave_normal_queries_answered(index_copy, city):
    """Issue 54 items 4-5, the attacks of bench.attacks in small: 12 connections trickling a body one byte
    a second (twice the old admission limit of 2 slots + 4 queued) kept every normal query at 503; two
    clients posting a PNG declared 64 x 64 whose data inflates 1000x held the compute slots. Now every
    normal query is answered, and each bomb is refused at once."""
    from bench.attacks import run_attacks

    photos = [p.read_bytes() for p in query_paths(city)[:5]]
    res = run_attacks(index_copy, photos, 6.0, 12, 2.0, every_s=1.0, server_args=("--max-queue", "4"))
    for phase, r in res.items():
        assert r["queries"] >= 3 and r["answered_200"] == r["queries"], (phase, r)
    slow = res["12 slow bodies"]
    assert slow["attackers_got"] and all(a.startswith("HTTP/1.1 408") for a in slow["attackers_got"]), slow
    bombs = next(r for phase, r in res.items() if "bombs" in phase)
    assert bombs["attackers_got"] and all(a.startswith("413") for a in bombs["attackers_got"]), bombs
    assert bombs["bombs_answered_max_s"] < 3.0, bombs
