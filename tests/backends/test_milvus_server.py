"""vpr.backends.milvus against a real Milvus server over the network: a Milvus 2.3 standalone server
(the `milvus` wheel) on loopback, which has no sparse vectors, so BoVW stays in the local inverted file;
build, queries with and without a prior (the faiss top-10), and the service through a server restart."""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time

import cv2
import httpx
import pytest

from service.process import Server, free_port
from tests.helpers import post_image, query_paths, same_up_to_ties
from vpr.backends.milvus_connect import connect, disconnect
from vpr.cli import main as cli
from vpr.images import read_gray
from vpr.index import Index
from vpr.retrieval import Retriever


class MilvusProcess:
    """tests/backends/milvus_server.py as a child process group on a fixed port; start() again after
    kill() restarts it on the same data and port."""

    def __init__(self, base, port: int):
        self.base, self.port, self.proc = base, port, None
        self.uri = f"http://127.0.0.1:{port}"

    def start(self, timeout: float = 120) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.backends.milvus_server", str(self.base), str(self.port)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            text=True,
        )
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout) or self.proc.stdout.readline().strip() != "ready":
            self.kill()
            raise RuntimeError(
                f"the Milvus server did not start within {timeout:g} s (logs: {self.base}/logs)"
            )

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


@pytest.fixture(scope="module")
def milvus_server(tmp_path_factory):
    pytest.importorskip("milvus", reason="the `milvus` wheel (a Milvus 2.3 server) is not installed")
    server = MilvusProcess(tmp_path_factory.mktemp("milvus_server"), free_port())
    try:
        server.start()
    except RuntimeError as exc:
        pytest.skip(str(exc))
    yield server
    server.kill()


@pytest.fixture(scope="module")
def server_index(milvus_server, city, tmp_path_factory):
    out = tmp_path_factory.mktemp("on_server") / "index"
    assert (
        cli(["index", str(city), "--out", str(out), "--backend", "milvus", "--milvus-uri", milvus_server.uri])
        == 0
    )
    return out


def test_a_milvus_without_sparse_vectors_keeps_bovw_local_and_answers_as_faiss(
    server_index, city_index, city, milvus_server
):
    backend = json.loads((server_index / "v0001" / "manifest.json").read_text())["backend"]
    assert backend["uri"] == milvus_server.uri and backend["server_version"].startswith("v2.3")
    assert backend["bovw"] == "local" and backend["nullable"] is False
    with Index.load(city_index) as fa, Index.load(server_index) as mi:
        assert "BoVW in the local inverted file" in mi.backend.describe()
        # one vector field per collection and no sparse field on 2.3: a collection per descriptor kind
        assert set(mi.backend.layout) == {"vlad", "netvlad"} and len(mi.backend.names) == 2
        for kind, name in mi.backend.layout.items():
            fields = {f["name"] for f in mi.backend.client.describe_collection(name)["fields"]}
            assert fields == {"id", kind, "lat", "lon"}
        rf, rm = Retriever(fa), Retriever(mi)
        for q in query_paths(city)[::4]:
            gray = read_gray(q)
            qa, qb = rf.encode(gray)[0], rm.encode(gray)[0]
            for method in ("bovw", "vlad", "learned", "fused"):
                same_up_to_ties(rf.shortlist(qa, method, 10), rm.shortlist(qb, method, 10))
            row = fa.row(5)
            prior = (row["lat"], row["lon"], 80.0)  # a filtered search on the server
            same_up_to_ties(
                rf.shortlist(qa, "vlad", 10, prior=prior), rm.shortlist(qb, "vlad", 10, prior=prior)
            )


def test_the_build_says_once_that_bovw_stays_local(city, milvus_server, tmp_path, capsys):
    out = tmp_path / "index"
    args = ["--backend", "milvus", "--milvus-uri", milvus_server.uri, "--no-cnn"]
    assert cli(["index", str(city), "--out", str(out), *args]) == 0
    err = capsys.readouterr().err
    assert err.count("has no sparse vectors (Milvus 2.4 or later)") == 1, err


def _ids(server, img) -> list[int] | int:
    r = httpx.post(server.url + "/v1/query", files={"image": ("q.jpg", img)}, timeout=60)
    return [m["id"] for m in r.json()["matches"]] if r.status_code == 200 else r.status_code


def _rows(uri: str, collection: str, ids: list[int]) -> set[int]:
    client = connect(uri)
    try:
        return {r["id"] for r in client.query(collection, ids=ids, output_fields=["id"])}
    finally:
        disconnect(client, uri)


def test_the_service_answers_503_while_the_server_is_down_and_catches_up(server_index, city, milvus_server):
    flipped = [
        cv2.imencode(".jpg", cv2.flip(cv2.imread(str(p)), 1))[1].tobytes() for p in query_paths(city)[6:8]
    ]
    collections = json.loads((server_index / "v0001" / "manifest.json").read_text())["backend"]["collections"]
    server = Server(server_index)
    try:

        def add(img):
            r = post_image(server.url, img)
            assert r.status_code == 201, r.text
            return r.json()["id"]

        first = add(flipped[0])
        assert _ids(server, flipped[0])[0] == first
        milvus_server.kill()
        assert _ids(server, flipped[0]) == 503  # the outage is a 503 with Retry-After, not a 500 or a hang
        assert httpx.get(server.url + "/readyz", timeout=30).status_code == 503
        during = add(flipped[1])  # durable in the index's log; Milvus hears of it later
        assert httpx.delete(server.url + "/v1/images/3", timeout=30).status_code == 200
        milvus_server.start()
        deadline = time.monotonic() + 90
        while (answer := _ids(server, flipped[1])) == 503 and time.monotonic() < deadline:
            time.sleep(1)
        assert answer[0] == during  # recovered, and the change logged during the outage reached the server
        while (ready := httpx.get(server.url + "/readyz", timeout=30)).status_code != 200:
            assert time.monotonic() < deadline, ready.text  # "not loaded (Loading, 50%)" for a while
            time.sleep(1)
        assert 3 not in _ids(server, query_paths(city)[3].read_bytes())
    finally:
        server.stop()
    for name in set(collections.values()):
        assert _rows(milvus_server.uri, name, [first, during, 3, 4]) == {first, during, 4}
