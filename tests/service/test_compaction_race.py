"""The service's background compaction against live writers (issue 54 item 1): several clients adding,
one removing, one querying, compactions every 0.2 s (asked for) or after every few changes (automatic),
on a real `vpr serve`; afterwards every acknowledged change is in the served index, in the log and in a
fresh restart, ids are never handed out twice, and no version is published that is not served."""

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import pytest

from service.process import Server
from tests.helpers import post_image, query_paths
from vpr.index import Index
from vpr.index.wal import LiveLog

RUN_S = 8.0


def _photos(city) -> list[bytes]:
    return [cv2.imencode(".jpg", cv2.flip(cv2.imread(str(p)), 1))[1].tobytes() for p in query_paths(city)[:6]]


def _settle(url: str, timeout: float = 60.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        status = httpx.get(url + "/v1/admin/compact", timeout=10).json()
        if not status["running"]:
            return status
        time.sleep(0.2)
    raise AssertionError(f"a compaction still runs after {timeout} s")


@pytest.mark.parametrize("how", ["asked-every-0.2s", "automatic-every-3"])
def test_acknowledged_changes_survive_compactions_racing_writers(index_copy, city, how):
    photos = _photos(city)
    extra = ("--compact-after-changes", "3" if how.startswith("automatic") else "0")
    server = Server(index_copy, *extra)
    lock = threading.Lock()
    added: dict[int, str] = {}  # acknowledged additions: id -> name
    removed: set[int] = set()  # acknowledged removals
    failures: list[str] = []
    stop = time.monotonic() + RUN_S

    def adder(k: int) -> None:
        n = 0
        while time.monotonic() < stop:
            name = f"w{k}-{n}.jpg"
            r = post_image(server.url, photos[(k + n) % len(photos)], name, name=name, timeout=60)
            n += 1
            with lock:
                if r.status_code != 201:
                    failures.append(f"add {name}: {r.status_code} {r.text[:200]}")
                elif r.json()["id"] in added:
                    failures.append(f"add {name}: id {r.json()['id']} handed out twice")
                else:
                    added[r.json()["id"]] = name

    def remover() -> None:
        base = iter(range(40))  # the version's own images, then acknowledged additions
        while time.monotonic() < stop:
            with lock:
                victim = next(base, None)
                if victim is None:
                    candidates = sorted(set(added) - removed)
                    victim = candidates[0] if candidates else None
            if victim is None:
                time.sleep(0.05)
                continue
            r = httpx.delete(f"{server.url}/v1/images/{victim}", timeout=60)
            with lock:
                if r.status_code == 200:
                    removed.add(victim)
                else:
                    failures.append(f"remove {victim}: {r.status_code} {r.text[:200]}")
            time.sleep(0.1)

    def querier() -> None:
        while time.monotonic() < stop:
            r = httpx.post(server.url + "/v1/query", files={"image": ("q.jpg", photos[0])}, timeout=60)
            if r.status_code != 200:
                with lock:
                    failures.append(f"query: {r.status_code} {r.text[:200]}")

    def compacter() -> None:
        while time.monotonic() < stop:
            r = httpx.post(server.url + "/v1/admin/compact", timeout=60)
            if r.status_code != 202:
                with lock:
                    failures.append(f"compact: {r.status_code}")
            time.sleep(0.2)

    try:
        jobs = [lambda k=k: adder(k) for k in range(3)] + [remover, querier]
        if how.startswith("asked"):
            jobs.append(compacter)
        with ThreadPoolExecutor(len(jobs)) as pool:
            for f in [pool.submit(job) for job in jobs]:
                f.result()
        status = _settle(server.url)
        assert not failures, failures[:5]
        assert added and removed and status["compactions"] >= 2, (len(added), len(removed), status)
        assert status["last"] and "error" not in status["last"], status
        for image_id, name in added.items():  # the served index
            r = httpx.get(f"{server.url}/v1/images/{image_id}", timeout=10)
            assert r.status_code == (404 if image_id in removed else 200), (image_id, r.text)
            if image_id not in removed:
                assert r.json()["name"] == name
        for image_id in removed:
            assert httpx.get(f"{server.url}/v1/images/{image_id}", timeout=10).status_code == 404
        served = httpx.get(server.url + "/readyz", timeout=10).json()
    finally:
        server.stop()
    # a fresh load: the version the service served, the log after it, every change in place
    with Index.load(index_copy) as index:
        assert index.version == served["index_version"] and len(index) == served["images"]
        assert len(index) == 40 + len(added) - len(removed)
        for image_id, name in added.items():
            row = index.get(image_id)
            assert (row is None) if image_id in removed else (row["name"] == name), image_id
        assert all(index.get(i) is None for i in removed)
        assert index.next_id() == max(added) + 1
    log = LiveLog(index_copy, index.manifest["folded_seq"])
    seqs = [op["seq"] for op in log.replay()]
    assert seqs == list(range(index.manifest["folded_seq"] + 1, index.manifest["folded_seq"] + 1 + len(seqs)))
    # no version published beside the served one but those it replaced (nothing left unserved)
    versions = sorted(p.name for p in index_copy.glob("v[0-9][0-9][0-9][0-9]"))
    assert versions[-1] == served["index_version"], versions
    server = Server(index_copy)  # and the service starts again on it
    try:
        assert httpx.get(server.url + "/readyz", timeout=10).json() == served
    finally:
        server.stop()
