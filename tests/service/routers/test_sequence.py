"""service.routers.sequence: POST /v1/query/sequence, streaming sessions, their limits and errors."""

import time

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.main import create_app
from tests.helpers import query_bytes


def _frames(city, places):
    return [("image", (f"f{i}.jpg", query_bytes(city, i), "image/jpeg")) for i in places]


def test_a_sequence_of_frames_answers_each_frame(client, city):
    r = client.post(
        "/v1/query/sequence", files=_frames(city, range(10, 18)), data={"length": "4", "top_k": "3"}
    )
    assert r.status_code == 200, r.text
    frames = r.json()["frames"]
    assert [f["filename"] for f in frames] == [f"f{i}.jpg" for i in range(10, 18)]
    assert [f["sequence_frames"] for f in frames] == [1, 2, 3, 4, 4, 4, 4, 4]
    assert [f["matches"][0]["id"] for f in frames] == list(range(10, 18))  # the city's ids are its places
    assert frames[-1]["position"]["lat"] == frames[-1]["matches"][0]["lat"] and len(frames[0]["matches"]) == 3
    assert frames[0]["timings_ms"]["decode"] > 0 and frames[0]["timings_ms"]["learned"] > 0
    bad = _frames(city, [1, 2]) + [("image", ("broken.jpg", b"\xff\xd8 not really", "image/jpeg"))]
    r = client.post("/v1/query/sequence", files=bad)
    assert r.status_code == 415 and r.json()["detail"].startswith("frame 3: broken.jpg"), r.text
    assert client.post("/v1/query/sequence", data={"length": "4"}).json() == {
        "detail": "missing the multipart field 'image'"
    }
    r = client.post("/v1/query/sequence", files=_frames(city, [1]), data={"length": "0"})
    assert r.status_code == 422


def test_a_session_streams_frames_and_is_closed(client, city):
    r = client.post("/v1/sessions", data={"length": "5"})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["sequence_length"] == 5 and s["frames_url"] == f"/v1/sessions/{s['id']}/frames"
    answers = []
    for i in range(20, 28):
        r = client.post(
            s["frames_url"], files={"image": (f"f{i}.jpg", query_bytes(city, i))}, data={"top_k": "2"}
        )
        assert r.status_code == 200, r.text
        answers.append(r.json())
    assert [a["frame"] for a in answers] == list(range(1, 9)) and answers[-1]["sequence_frames"] == 5
    assert [a["matches"][0]["id"] for a in answers] == list(range(20, 28))
    assert answers[-1]["matches"][0]["score"] > answers[-1]["matches"][1]["score"]
    r = client.post(s["frames_url"], files={"image": ("x.jpg", b"garbage")})
    assert r.status_code == 415  # a bad frame is refused; the session goes on
    r = client.post(s["frames_url"], files={"image": ("f28.jpg", query_bytes(city, 28))})
    assert r.json()["frame"] == 9 and r.json()["matches"][0]["id"] == 28
    assert client.delete(f"/v1/sessions/{s['id']}").status_code == 204
    r = client.post(s["frames_url"], files={"image": ("f.jpg", query_bytes(city, 1))})
    assert r.status_code == 404 and "no open session" in r.json()["detail"]
    assert client.delete(f"/v1/sessions/{s['id']}").status_code == 404


def test_additions_restart_a_session_on_the_grown_database(client, city):
    s = client.post("/v1/sessions", data={"length": "3"}).json()
    for i in (5, 6):
        client.post(s["frames_url"], files={"image": ("f.jpg", query_bytes(city, i))})
    added = client.post(
        "/v1/images", files={"image": ("n.jpg", query_bytes(city, 30))}, data={"lat": "1", "lon": "2"}
    )
    assert added.status_code == 201
    r = client.post(s["frames_url"], files={"image": ("f.jpg", query_bytes(city, 30))}).json()
    assert r["restarted"] is True and r["frame"] == 1
    assert r["matches"][0]["id"] in (30, added.json()["id"])  # the addition is searched too
    assert client.delete("/v1/images/30").status_code == 200
    r = client.post(s["frames_url"], files={"image": ("f.jpg", query_bytes(city, 30))}).json()
    assert r["restarted"] is False and 30 not in [m["id"] for m in r["matches"]]  # removed: never answered


@pytest.fixture()
def small_client(index_copy):
    settings = Settings(index=str(index_copy), max_sessions=2, session_ttl_s=0.5, max_sequence_frames=3)
    with TestClient(create_app(settings)) as c:
        yield c


def test_sessions_are_capped_and_expire(small_client, city):
    ids = [small_client.post("/v1/sessions").json()["id"] for _ in range(2)]
    full = small_client.post("/v1/sessions")
    assert full.status_code == 429 and "too many open sessions (2)" in full.json()["detail"]
    assert "Retry-After" in full.headers
    time.sleep(0.7)  # both idle past their expiry: closed, room again
    r = small_client.post(f"/v1/sessions/{ids[0]}/frames", files={"image": ("f.jpg", query_bytes(city, 1))})
    assert r.status_code == 404 and "idle for over 0.5 s" in r.json()["detail"]
    assert small_client.post("/v1/sessions").status_code == 201
    r = small_client.post("/v1/query/sequence", files=_frames(city, range(4)))
    assert r.status_code == 422 and "at most 3 per request" in r.json()["detail"]


def test_a_request_whose_frames_decode_to_too_many_pixels_is_refused_before_decoding(index_copy, city):
    settings = Settings(index=str(index_copy), max_request_pixels=3 * 640 * 480)
    with TestClient(create_app(settings)) as c:
        ok = c.post("/v1/query/sequence", files=_frames(city, range(3)), data={"length": "2"})
        assert ok.status_code == 200, ok.text
        r = c.post("/v1/query/sequence", files=_frames(city, range(4)), data={"length": "2"})
        assert r.status_code == 413 and "exceed the limit of 921600 pixels per request" in r.json()["detail"]
