"""vpr.backends.milvus: the same answers as faiss, live changes, outages, compaction, errors (Milvus Lite)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import httpx
import pytest

from service.process import Server
from tests.helpers import add_features, post_image, query_paths, same_up_to_ties
from vpr import config, search
from vpr.backends.milvus import connect, disconnect
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.errors import VprIndexError
from vpr.evaluation import main as evaluate
from vpr.images import read_gray
from vpr.index import Index, build
from vpr.index.compact import main as compact
from vpr.retrieval import Retriever


@pytest.fixture(scope="module")
def milvus_index(city, tmp_path_factory):
    """The city of `city_index`, indexed through the CLI into Milvus Lite (INDEX/milvus.db)."""
    out = tmp_path_factory.mktemp("milvus") / "index"
    assert cli(["index", str(city), "--out", str(out), "--backend", "milvus"]) == 0
    return out


def _rows_in_collection(index) -> int:
    """Rows in the index's Milvus collection (removed ones excluded), asked of Milvus itself."""
    b = index.backend
    return int(b.client.query(b.collection, filter="", output_fields=["count(*)"])[0]["count(*)"])


def _copy(milvus_index, tmp_path):
    idx = tmp_path / "index"
    shutil.copytree(milvus_index, idx)
    return idx


def _flipped(city, i):
    """A query mirrored: a place the index does not hold."""
    return cv2.flip(read_gray(query_paths(city)[i]), 1)


def _milvus_rows(index_dir, ids):
    manifest = json.loads((index_dir / "v0001" / "manifest.json").read_text())
    uri = str(index_dir / manifest["backend"]["uri"])
    name = manifest["backend"]["collection"]
    client = connect(uri)
    try:
        client.load_collection(name)
        return {r["id"] for r in client.query(name, ids=ids, output_fields=["id"])}
    finally:
        disconnect(client, uri)


def _live_ids(index, ids):
    res = index.backend.client.query(index.backend.collection, ids=ids, output_fields=["id"])
    return {row["id"] for row in res}


def test_netvlad_indexed_on_ray_into_milvus_matches_exact_search(trained_model, city, tmp_path):
    from vpr.images import read_gray
    from vpr.index import Index
    from vpr.retrieval import Retriever

    _, model = trained_model
    out = tmp_path / "index"
    args = ["--netvlad", str(model), "--backend", "milvus", "--engine", "ray"]
    assert cli(["index", str(city), "--out", str(out), *args]) == 0
    with Index.load(out) as index:
        assert index.backend.name == "milvus" and "learned" in index.kinds
        r = Retriever(index)
        for q in sorted((city / "images" / "test" / "queries").glob("*.jpg"))[:8]:
            qf, _ = r.encode(read_gray(q))
            same_up_to_ties(r.shortlist(qf, "learned", 10), r.shortlist(qf, "learned", 10, stage="exact"))


def test_milvus_gives_the_faiss_top10(city_index, milvus_index, city):
    manifest = json.loads((milvus_index / "v0001" / "manifest.json").read_text())
    assert manifest["backend"]["name"] == "milvus" and manifest["backend"]["uri"] == "milvus.db"
    assert not (milvus_index / "v0001" / "vlad" / "ann.faiss").exists()  # Milvus does the searching
    with Index.load(city_index) as fa, Index.load(milvus_index) as mi:
        assert mi.backend.name == "milvus" and fa.backend.name == "faiss"
        rf, rm = Retriever(fa), Retriever(mi)
        for q in query_paths(city)[::2]:
            gray = read_gray(q)
            qa, qb = rf.encode(gray)[0], rm.encode(gray)[0]
            for method in ("bovw", "vlad", "fused"):
                same_up_to_ties(rf.shortlist(qa, method, 10), rm.shortlist(qb, method, 10))
            # a position prior is a filtered Milvus search: same answer as the faiss path, all inside
            row = fa.row(5)
            prior = (row["lat"], row["lon"], 80.0)
            s, pos = rm.shortlist(qb, "vlad", 10, prior=prior)
            same_up_to_ties(rf.shortlist(qa, "vlad", 10, prior=prior), (s, pos))
            inside = search.within(fa.latlon, fa.alive, prior)
            assert 0 < len(pos) < len(fa) and set(pos.tolist()) <= set(inside.tolist())


def test_milvus_hnsw_index(city, city_index, tmp_path):
    out = tmp_path / "hnsw"
    conf = config.resolve(
        "default", {"backend": "milvus", "milvus": {"index": "HNSW", "collection": "city_hnsw"}}
    )
    build.main(conf, load_dataset(city), out)
    with Index.load(city_index) as fa, Index.load(out) as mi:
        assert mi.manifest["backend"]["params"]["index"] == "HNSW" and mi.backend.collection == "city_hnsw"
        assert mi.backend.client.describe_index("city_hnsw", "vlad")["index_type"] == "HNSW"
        rf, rm = Retriever(fa), Retriever(mi)
        for q in query_paths(city)[:10]:
            gray = read_gray(q)
            same_up_to_ties(
                rf.shortlist(rf.encode(gray)[0], "vlad", 10), rm.shortlist(rm.encode(gray)[0], "vlad", 10)
            )
    # a collection name that is taken is refused, not overwritten
    with pytest.raises(VprIndexError, match="already has a collection 'city_hnsw'"):
        build.main(conf, load_dataset(city), out)


def test_milvus_recall_equals_faiss_through_vpr_eval(city_index, milvus_index, city, tmp_path):
    kw = {"methods": ("bovw", "vlad", "fused"), "limit": 20}
    ds = load_dataset(city)
    fa = evaluate(city_index, ds, tmp_path / "faiss", **kw)
    mi = evaluate(milvus_index, ds, tmp_path / "milvus", **kw)
    for a, b in zip(fa["results"], mi["results"]):
        assert (a["method"], a["stage"]) == (b["method"], b["stage"])
        for n in a["recall"]:
            assert abs(a["recall"][n] - b["recall"][n]) <= 0.01, (a, b)
    assert {r["recall"]["1"] for r in mi["results"] if r["stage"] == "rerank"} == {1.0}


def test_service_add_and_delete_reach_milvus_and_survive_restart(milvus_index, city, tmp_path):
    idx = _copy(milvus_index, tmp_path)
    img = cv2.imencode(".jpg", cv2.flip(cv2.imread(str(query_paths(city)[7])), 1))[1].tobytes()
    server = Server(idx)
    try:
        r = post_image(server.url, img, "new.jpg")
        assert r.status_code == 201, r.text
        new_id = r.json()["id"]
        assert httpx.delete(server.url + "/v1/images/3", timeout=30).status_code == 200
        top = httpx.post(server.url + "/v1/query", files={"image": ("q.jpg", img)}, timeout=60).json()
        assert top["matches"][0]["id"] == new_id
        assert httpx.get(server.url + "/v1/index").json()["backend"].startswith("milvus ")
    finally:
        server.stop()
    # the collection itself holds the addition and not the deleted image
    assert _milvus_rows(idx, [new_id, 3, 4]) == {new_id, 4}
    server = Server(idx)
    try:
        top = httpx.post(server.url + "/v1/query", files={"image": ("q.jpg", img)}, timeout=60).json()
        assert top["matches"][0]["id"] == new_id
        assert httpx.get(server.url + "/v1/images/3", timeout=30).status_code == 404
        q3 = query_paths(city)[3].read_bytes()
        ids = [
            m["id"]
            for m in httpx.post(server.url + "/v1/query", files={"image": ("q.jpg", q3)}).json()["matches"]
        ]
        assert 3 not in ids
    finally:
        server.stop()


def test_a_change_cut_short_before_milvus_reaches_it_at_the_next_load(milvus_index, city, tmp_path):
    idx, gray = _copy(milvus_index, tmp_path), _flipped(city, 4)
    with Index.load(idx) as index:
        qf, _ = Retriever(index).encode(gray)

        def crash(*_):
            raise KeyboardInterrupt  # the process dies after the log line, before Milvus heard of it

        index.backend.add = index.backend.remove = crash
        with pytest.raises(KeyboardInterrupt):
            add_features(index, qf)
        with pytest.raises(KeyboardInterrupt):
            index.remove(6)
        new_id = index.next_id() - 1
    assert _milvus_rows(idx, [new_id, 6]) == {6}
    Index.load(idx).close()  # loading replays the log into Milvus
    assert _milvus_rows(idx, [new_id, 6]) == {new_id}


def test_milvus_compaction_keeps_the_collection_in_step(milvus_index, city, tmp_path):
    idx, gray = _copy(milvus_index, tmp_path), _flipped(city, 2)
    with Index.load(idx) as index:
        r = Retriever(index)
        qf, _ = r.encode(gray)
        new_id = add_features(index, qf)
        assert index.remove(0)
    version = compact(idx)
    assert version.name == "v0002"
    with Index.load(idx) as index:
        assert index.backend.name == "milvus" and _rows_in_collection(index) == len(index) == 40
        r = Retriever(index)
        qf, _ = r.encode(gray)
        assert r.shortlist(qf, "vlad", 1).positions.tolist() == [index.pos_of(new_id)]
        assert index.pos_of(0) is None
        assert index.row(int(r.shortlist(qf, "fused", 40).positions.max()))["id"] != 0


def test_a_busy_milvus_lite_folder_is_a_one_line_error(milvus_index, city, tmp_path, capsys):
    idx = _copy(milvus_index, tmp_path)
    # Milvus Lite admits one process: a second one is told what to do
    code = f"import time; from pymilvus import MilvusClient; MilvusClient({str(idx / 'milvus.db')!r}); "
    holder = subprocess.Popen(
        [sys.executable, "-c", code + "print('ready', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert holder.stdout.readline().strip() == b"ready"
        assert cli(["query", str(idx), str(query_paths(city)[0])]) != 0
        err = capsys.readouterr().err
        assert "in use by another process" in err and "Traceback" not in err
    finally:
        holder.kill()
        holder.wait()


def test_a_dropped_collection_is_a_one_line_error(milvus_index, city, tmp_path, capsys):
    idx = _copy(milvus_index, tmp_path)
    manifest = json.loads((idx / "v0001" / "manifest.json").read_text())
    client = connect(str(idx / "milvus.db"))
    client.drop_collection(manifest["backend"]["collection"])
    disconnect(client, str(idx / "milvus.db"))
    assert cli(["query", str(idx), str(query_paths(city)[0])]) != 0
    assert "has no collection" in capsys.readouterr().err


def test_an_interrupted_milvus_build_leaves_no_collection(city, tmp_path, monkeypatch):
    from vpr.backends import milvus_rows

    def interrupted(*_, **__):
        raise KeyboardInterrupt  # Ctrl-C while the rows are being inserted

    monkeypatch.setattr(milvus_rows, "milvus_row", interrupted)
    conf = config.resolve("small", {"backend": "milvus", "milvus": {"collection": "unfinished"}})
    with pytest.raises(KeyboardInterrupt):
        build.main(conf, load_dataset(city), tmp_path / "index")
    uri = str(tmp_path / "index" / "milvus.db")
    client = connect(uri)
    try:
        assert not client.has_collection("unfinished")
    finally:
        disconnect(client, uri)
    assert not (tmp_path / "index" / "CURRENT").exists()


def test_a_change_milvus_refuses_stands_and_is_sent_again(milvus_index, city, tmp_path, caplog):
    idx, gray = _copy(milvus_index, tmp_path), _flipped(city, 9)
    with Index.load(idx) as index:
        r = Retriever(index)
        qf, _ = r.encode(gray)
        real = index.backend.client.upsert

        def down(*a, **k):
            raise ConnectionError("Milvus is down")

        index.backend.client.upsert = down
        new_id = add_features(index, qf)
        assert "will be sent again" in caplog.text and index.get(new_id) is not None  # acknowledged
        assert _live_ids(index, [new_id]) == set()
        index.backend.client.upsert = real
        # the next search sends it first, and finds it
        assert index.row(int(r.shortlist(qf, "vlad", 1).positions[0]))["id"] == new_id
        assert _live_ids(index, [new_id]) == {new_id}
