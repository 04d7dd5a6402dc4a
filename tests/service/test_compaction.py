"""The service compacts itself (service.compaction): after a number of changes and when asked, in the
background, without refusing a query or a write, and a crash at any step loses nothing acknowledged."""

import time

import cv2
import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.main import create_app
from tests.helpers import query_paths
from vpr.index import Index
from vpr.index.compact import Snapshot, fold


def _photo(city, i: int) -> bytes:
    return cv2.imencode(".jpg", cv2.flip(cv2.imread(str(query_paths(city)[i])), 1))[1].tobytes()


def _add(c, data: bytes, name: str, headers=None):
    form = {"lat": "55.8", "lon": "13.3", "name": name}
    r = c.post("/v1/images", files={"image": (name, data)}, data=form, headers=headers or {})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _settled(c, version: str, headers=None, timeout: float = 120.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = c.get("/v1/admin/compact", headers=headers or {}).json()
        if not s["running"] and s["index_version"] == version:
            return s
        time.sleep(0.2)
    raise AssertionError(f"no compaction to {version} within {timeout} s: {s}")


def test_the_service_folds_its_changes_after_a_number_of_them(index_copy, city):
    settings = Settings(index=str(index_copy), compact_after_changes=3)
    with TestClient(create_app(settings)) as c:
        ids = [_add(c, _photo(city, i), f"new{i}.jpg") for i in range(2)]
        assert c.get("/v1/admin/compact").json()["unfolded_changes"] == 2
        assert c.delete("/v1/images/5").status_code == 200  # the third change starts it
        status = _settled(c, "v0002")
        assert status["compactions"] == 1 and status["unfolded_changes"] == 0
        assert status["last"]["images"] == 41 and status["last"]["folded_seq"] == 3
        assert c.get("/readyz").json() == {"status": "ready", "index_version": "v0002", "images": 41}
        r = c.post("/v1/query", files={"image": ("q.jpg", _photo(city, 0))})
        assert r.status_code == 200 and r.json()["matches"][0]["id"] == ids[0]
        assert c.get("/v1/images/5").status_code == 404 and c.get(f"/v1/images/{ids[1]}").status_code == 200
        assert _add(c, _photo(city, 3), "after.jpg") == 42  # ids go on; the new version takes writes
    with Index.load(index_copy) as index:  # restarted: the version, then the one change after it
        assert index.version == "v0002" and index.num_base == 41 and index.num_added == 1
        assert not (index_copy / "live" / "feats" / f"{ids[0]}.npz").exists()  # folded: its file went


def test_changes_made_while_it_compacts_are_kept(index_copy, city, monkeypatch):
    """Writes go on while the version is written: they are replayed on the new version, not lost."""
    from service import compaction

    made = {}
    auth = {"Authorization": "Bearer s3cret"}

    def fold_with_a_write_meanwhile(index, root, snap):
        if "id" not in made:  # the first compaction: a real request, mid-compaction
            made["id"] = _add(client, _photo(city, 1), "meanwhile.jpg", auth)
        return fold(index, root, snap)

    monkeypatch.setattr(compaction, "fold", fold_with_a_write_meanwhile)
    settings = Settings(index=str(index_copy), compact_after_changes=0, api_token="s3cret")
    with TestClient(create_app(settings)) as client:
        first = _add(client, _photo(city, 0), "first.jpg", auth)
        assert client.post("/v1/admin/compact").status_code == 401  # an admin request needs the token
        assert client.get("/v1/admin/compact").status_code == 401
        r = client.post("/v1/admin/compact", headers=auth)
        assert r.status_code == 202 and r.json()["started"] is True
        status = _settled(client, "v0002", auth)
        assert status["last"]["folded_seq"] == 1 and status["unfolded_changes"] == 1  # the write meanwhile
        for image_id in (first, made["id"]):
            assert client.get(f"/v1/images/{image_id}").status_code == 200
        r = client.post("/v1/admin/compact", headers=auth)  # once more: folds the write made meanwhile
        assert r.status_code == 202
        assert _settled(client, "v0003", auth)["unfolded_changes"] == 0
    with Index.load(index_copy) as index:
        assert index.version == "v0003" and index.num_added == 0 and len(index) == 42


@pytest.mark.parametrize("crash", ["after publishing", "after the log was pruned"])
def test_a_crash_at_any_step_of_a_compaction_loses_nothing(index_copy, city, crash, vpr_log):
    """The steps of the service's compaction with writes between them, then a 'crash' (the process's
    state dropped) and a fresh load: every acknowledged change is there, and no file is called a stray."""
    from tests.helpers import add_features
    from vpr.images import read_image
    from vpr.retrieval import Retriever

    img = read_image(query_paths(city)[2])
    index = Index.load(index_copy)
    qf = Retriever(index).encode(img)[0]
    before = [add_features(index, qf, f"b{i}.jpg") for i in range(3)]
    assert index.remove(before[1]) and index.remove(7)
    snap = Snapshot.of(index)
    after = add_features(index, qf, "during.jpg")  # a write while the version is written
    fold(index, index_copy, snap)
    assert index.remove(before[0])  # a write after publishing, before the swap
    if crash == "after the log was pruned":
        index.log.keep_after(snap.seq)  # prune, cut short before the files of folded additions go
    index.close()
    vpr_log.clear()
    with Index.load(index_copy) as fresh:
        assert fresh.version == "v0002" and fresh.num_base == 40 - 1 + 2
        assert fresh.get(before[0]) is None and fresh.get(before[1]) is None and fresh.get(7) is None
        assert fresh.get(before[2])["name"] == "b2.jpg" and fresh.get(after)["name"] == "during.jpg"
        assert fresh.num_added == 1 and fresh.live.removed == {before[0]}
        assert fresh.next_id() == after + 1
    assert "no log line" not in vpr_log.text, vpr_log.text
