"""The attack pass of issue 41, as tests: hostile options, decode-time bombs, uploads beyond the queue,
sessions held by failing frames, additions out of time, writers pointed at a version folder."""

import asyncio
import io
import struct
import time
import zlib

import numpy as np
import pytest
from fastapi import HTTPException
from fastapi.testclient import TestClient
from PIL import Image

from service.config import Settings
from service.limits import AdmissionMiddleware
from service.main import create_app
from tests.helpers import query_bytes
from vpr.errors import VprIndexError
from vpr.index import writer_lock
from vpr.runtime import OutOfTime, check_deadline, deadline, remaining_ms

HOSTILE_OPTIONS = [
    '{"fusion":{"weights":5}}',
    '{"verification":{"max_iters":"abc"}}',
    '{"verification":{"ratio":"x"}}',
    '{"verification":{"ratio":1e308}}',
    '{"verification":{"min_inliers":"a"}}',
    '{"verification":{"min_inliers":null}}',
    '{"verification":{"model":["x"]}}',
    '{"verification":{"max_iters":30000000,"confidence":1.0}}',
    '{"pose":{"threshold_px":1e308}}',
    '{"pose":{"threshold_px":1e-9,"iterations":300000,"focal_search":false}}',
    '{"pose":{"threshold_px":-1}}',
    '{"verification":{"min_inliers":1.5}}',
    "[" * 2000,
    '{"a":' * 1000 + "1" + "}" * 1000,
]


@pytest.mark.parametrize("text", HOSTILE_OPTIONS, ids=range(len(HOSTILE_OPTIONS)))
def test_hostile_options_are_one_line_4xx_never_a_500(client, city, text):
    r = client.post(
        "/v1/query", files={"image": ("q.jpg", query_bytes(city, 1))}, data={"options": text[:4096]}
    )
    assert r.status_code in (400, 422), r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and "\n" not in detail
    assert detail.startswith(("query.", "options:", "unknown")), detail


def _progressive_bomb(scans: int) -> bytes:
    im = Image.fromarray((np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8))
    buf = io.BytesIO()
    im.save(buf, "JPEG", progressive=True)
    data = buf.getvalue()
    last = data.rindex(b"\xff\xda")
    return data[:last] + data[last:-2] * scans + data[-2:]


def _tiled_tiff(w: int, h: int, tile_w: int, tile_h: int) -> bytes:
    """A grey deflate TIFF whose header says w x h but holds one tile_w x tile_h tile."""
    raw = zlib.compress(bytes(tile_w * tile_h), 9)
    tags = [(256, 4, w), (257, 4, h), (258, 3, 8), (259, 3, 8), (262, 3, 1), (277, 3, 1)]
    tags += [(322, 4, tile_w), (323, 4, tile_h), (324, 4, 0), (325, 4, len(raw))]
    data_at = 8 + 2 + 12 * len(tags) + 4
    out = b"II*\x00" + struct.pack("<IH", 8, len(tags))
    for tag, typ, value in tags:
        value = data_at if tag == 324 else value
        packed = struct.pack("<HH", value, 0) if typ == 3 else struct.pack("<I", value)
        out += struct.pack("<HHI", tag, typ, 1) + packed
    return out + struct.pack("<I", 0) + raw


def test_decode_time_bombs_are_refused_from_what_decoding_would_do(client):
    r = client.post("/v1/query", files={"image": ("p.jpg", _progressive_bomb(200))})
    assert r.status_code == 413 and "a JPEG of 209 scans (the limit is 100" in r.json()["detail"]
    r = client.post("/v1/query", files={"image": ("t.tif", _tiled_tiff(100, 100, 4096, 4096))})
    assert r.status_code == 413 and "100x100 pixels with 4096x4096 tiles" in r.json()["detail"]
    # an honest tiled TIFF (tiles overhang the image by less than a tile) and progressive JPEG still decode
    from vpr.images import decode_image

    assert decode_image(_tiled_tiff(100, 100, 112, 112)).shape[:2] == (100, 100)
    assert decode_image(_progressive_bomb(0)).shape[:2] == (64, 64)


def test_the_deadline_caps_every_stage_and_ends_work_out_of_time():
    assert remaining_ms() == float("inf")
    with deadline(time.monotonic() + 10):
        assert 9_000 < remaining_ms() <= 10_000
        check_deadline("x")
    with deadline(time.monotonic() - 1), pytest.raises(OutOfTime, match="before the pose"):
        check_deadline("the pose")
    assert remaining_ms() == float("inf")


def test_a_query_past_its_deadline_verifies_nothing_and_stops(index_copy, city):
    from vpr.images import decode_image
    from vpr.index import Index
    from vpr.retrieval import Retriever

    with Index.load(index_copy) as index:
        r = Retriever(index)
        qf, _ = r.encode(decode_image(query_bytes(city, 2)))
        found = r.shortlist(qf, "fused", 10)
        with deadline(time.monotonic() - 0.001):
            verified, _ = r.verify(qf, found.positions)
            assert verified == [None] * len(found.positions)  # no budget left: no RANSAC started
            with pytest.raises(OutOfTime):
                r.query(decode_image(query_bytes(city, 2)))


def test_uploads_beyond_the_queue_are_refused_before_their_body_is_read():
    """The admission check comes from the headers: while the compute queue is full an upload's body is
    never received; otherwise the bytes being received by all uploads together stay within the limit."""
    received = []
    entered = asyncio.Event()
    release = asyncio.Event()

    async def app(scope, receive, send):
        entered.set()
        await release.wait()
        received.append((await receive())["body"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    queue = {"full": False}
    mw = AdmissionMiddleware(
        app, busy=lambda: "66 requests in flight" if queue["full"] else None, max_bytes=15
    )
    sent = []

    async def scenario():
        async def receive():
            return {"type": "http.request", "body": b"x" * 10, "more_body": False}

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "method": "POST", "path": "/v1/query", "headers": []}
        first = asyncio.ensure_future(mw(scope, receive, send))
        await entered.wait()
        queue["full"] = True
        frames = {**scope, "path": "/v1/sessions/abc/frames"}
        await mw(frames, receive, send)  # a session's frame too: refused at once, from its headers
        assert sent[0]["status"] == 503 and b"overloaded: 66 requests in flight" in sent[1]["body"]
        queue["full"] = False
        release.set()
        await first
        assert received == [b"x" * 10] and mw.held == 0  # its bytes are given back when it is answered

        async def holds():  # a body that stays unanswered holds its bytes ...
            await receive_counted["fn"]()
            await release2.wait()

        release2 = asyncio.Event()
        receive_counted = {}

        async def app2(scope, receive, send):
            receive_counted["fn"] = receive
            await holds()

        mw.app = app2
        held = asyncio.ensure_future(mw(scope, receive, send))
        await asyncio.sleep(0)
        assert mw.held == 10

        async def app3(scope, receive, send):
            await receive()

        mw.app = app3
        with pytest.raises(HTTPException) as err:  # ... and the next 10 would pass the limit of 15
            await mw(scope, receive, send)
        assert err.value.status_code == 503 and "10 bytes of uploads are being received" in err.value.detail
        release2.set()
        await held
        assert mw.held == 0
        await mw({**scope, "path": "/v1/images/3", "method": "GET"}, receive, send)  # not an upload

    asyncio.run(scenario())


def test_only_answered_frames_renew_a_session(index_copy, city):
    settings = Settings(index=str(index_copy), session_ttl_s=0.6)
    with TestClient(create_app(settings)) as c:
        sid = c.post("/v1/sessions").json()["id"]
        for _ in range(4):  # empty frames every 0.2 s: each answered 400, none renews the session
            time.sleep(0.2)
            r = c.post(f"/v1/sessions/{sid}/frames", files={"image": ("f.jpg", b"")})
            if r.status_code == 404:
                break
            assert r.status_code == 400
        assert r.status_code == 404 and "idle for over 0.6 s" in r.json()["detail"]
        sid = c.post("/v1/sessions").json()["id"]
        for _ in range(4):  # answered frames keep it open
            time.sleep(0.2)
            assert (
                c.post(
                    f"/v1/sessions/{sid}/frames", files={"image": ("f.jpg", query_bytes(city, 1))}
                ).status_code
                == 200
            )


def test_an_addition_answered_504_is_never_committed(index_copy, city, monkeypatch):
    """Issue 41: with a 0.2 s budget two additions were answered 504 and committed all the same."""
    from vpr.index import additions

    slow = additions.prepare

    def prepare(*a, **kw):
        out = slow(*a, **kw)
        time.sleep(0.5)  # the budget runs out while the features are made
        return out

    monkeypatch.setattr(additions, "prepare", prepare)
    settings = Settings(index=str(index_copy), request_timeout_s=0.3)
    with TestClient(create_app(settings)) as c:
        before = c.get("/v1/index").json()
        r = c.post(
            "/v1/images", files={"image": ("a.jpg", query_bytes(city, 3))}, data={"lat": 55.8, "lon": 13.3}
        )
        assert r.status_code == 504, r.text
        time.sleep(0.5)  # the worker thread ends: it stopped before writing anything
        assert c.get("/v1/index").json() == before
    assert (
        not (index_copy / "live" / "wal.log").exists()
        or b'"op":"add"' not in (index_copy / "live" / "wal.log").read_bytes()
    )


def test_writers_refuse_a_version_folder(index_copy):
    """Issue 41: `vpr serve idx/v0001` made idx/v0001/live/.writer.lock, and then idx no longer loaded."""
    version = index_copy / "v0001"
    with (
        pytest.raises(VprIndexError, match=r"v0001 is a version folder of the index .*: give "),
        writer_lock(version, "vpr serve"),
    ):
        pass
    assert not (version / "live").exists()
    with writer_lock(index_copy, "vpr serve"):
        assert (index_copy / "live" / ".writer.lock").is_file()
