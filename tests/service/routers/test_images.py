"""service.routers.images: add, get, thumbnail, delete, idempotency."""

import io

import cv2
import numpy as np
import pytest
from PIL import ExifTags, Image

from tests.helpers import png_header_bomb, query_bytes
from vpr.index import Index


def _jpeg_with_gps(img: np.ndarray, lat: float, lon: float) -> bytes:
    pil = Image.fromarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    exif = pil.getexif()

    def dms(x):
        d = int(x)
        m = int((x - d) * 60)
        return (float(d), float(m), round(((x - d) * 60 - m) * 60, 3))

    exif.get_ifd(ExifTags.IFD.GPSInfo).update({1: "N", 2: dms(lat), 3: "E", 4: dms(lon)})
    buf = io.BytesIO()
    pil.save(buf, "JPEG", exif=exif, quality=92)
    return buf.getvalue()


def test_add_get_thumbnail_delete(client, city):
    q = query_bytes(city, 3)
    new = cv2.flip(cv2.imdecode(np.frombuffer(q, np.uint8), cv2.IMREAD_COLOR), 1)  # a place not in the index
    _ok, enc = cv2.imencode(".png", new)
    r = client.post(
        "/v1/images", files={"image": ("new.png", enc.tobytes())}, data={"lat": "55.71", "lon": "13.2"}
    )
    assert r.status_code == 201, r.text
    new_id = r.json()["id"]
    assert new_id == 40
    meta = client.get(f"/v1/images/{new_id}").json()
    assert meta["lat"] == 55.71 and meta["added"] is True and meta["name"] == "new.png"
    thumb = client.get(f"/v1/images/{new_id}/thumbnail")
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    flipped_query = cv2.imencode(".jpg", new)[1].tobytes()
    hit = client.post("/v1/query", files={"image": ("q.jpg", flipped_query)}).json()
    assert hit["matches"][0]["id"] == new_id
    assert client.get("/v1/index").json()["added"] == 1
    # EXIF GPS instead of form fields
    r = client.post("/v1/images", files={"image": ("g.jpg", _jpeg_with_gps(new, 55.72, 13.21))})
    assert r.status_code == 201 and client.get(f"/v1/images/{r.json()['id']}").json()["lat"] == pytest.approx(
        55.72, abs=1e-4
    )
    assert client.delete(f"/v1/images/{new_id}").json() == {"id": new_id, "removed": True}
    assert client.get(f"/v1/images/{new_id}").status_code == 404
    assert client.delete(f"/v1/images/{new_id}").status_code == 404
    after = client.post("/v1/query", files={"image": ("q.jpg", flipped_query)}).json()
    assert all(m["id"] != new_id for m in after["matches"])
    assert client.delete("/v1/images/3").status_code == 200  # a base image can be removed too
    assert 3 not in [
        m["id"] for m in client.post("/v1/query", files={"image": ("q.jpg", q)}).json()["matches"]
    ]


def test_add_errors(client, city):
    blank = cv2.imencode(".png", np.full((100, 100), 128, np.uint8))[1].tobytes()
    assert (
        client.post(
            "/v1/images", files={"image": ("b.png", blank)}, data={"lat": "1", "lon": "1"}
        ).status_code
        == 422
    )
    nogps = cv2.imencode(".jpg", cv2.imdecode(np.frombuffer(query_bytes(city, 1), np.uint8), 1))[1].tobytes()
    r = client.post("/v1/images", files={"image": ("n.jpg", nogps)})
    assert r.status_code == 422 and "no EXIF GPS" in r.json()["detail"]
    assert (
        client.post(
            "/v1/images", files={"image": ("n.jpg", b"junk")}, data={"lat": "1", "lon": "1"}
        ).status_code
        == 415
    )
    assert client.post("/v1/images", files={"image": ("n.jpg", nogps)}, data={"lat": "1"}).status_code == 422
    assert client.get("/v1/images/99999").status_code == 404
    assert client.get("/v1/images/abc").status_code == 422


def test_bad_input_never_corrupts_the_index(client, index_copy, city):
    for payload in (b"", b"junk", png_header_bomb()):
        client.post("/v1/images", files={"image": ("x.png", payload)}, data={"lat": "1", "lon": "1"})
    client.post("/v1/query", files={"image": ("x.png", b"junk")})
    index = Index.load(index_copy)
    assert len(index) == 40 and index.live.seq == 0


@pytest.mark.parametrize("image_id", [str(2**63), str(2**64), str(-(2**63) - 1), "-1"])
def test_ids_outside_int64_are_422_not_500(client, image_id):
    for method, path in (
        ("GET", f"/v1/images/{image_id}"),
        ("GET", f"/v1/images/{image_id}/thumbnail"),
        ("DELETE", f"/v1/images/{image_id}"),
    ):
        r = client.request(method, path)
        assert r.status_code == 422, (method, path, r.status_code)
    assert client.get("/v1/positions?limit=-1").status_code == 422


def test_a_retried_add_with_its_idempotency_key_returns_the_first_id(client, city):
    photo = {"image": ("x.jpg", query_bytes(city, 3))}
    headers = {"Idempotency-Key": "upload-7f3a"}
    first = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"}, headers=headers)
    again = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"}, headers=headers)
    assert first.status_code == 201 and again.json()["id"] == first.json()["id"]
    other = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"})
    assert other.json()["id"] == first.json()["id"] + 1
    assert client.get("/v1/index").json()["images"] == 42


def test_thumbnails_decode_reduced_once_in_a_compute_slot(client, tmp_path, monkeypatch):
    from PIL import Image

    from service.routers import images as router
    from vpr.images import open_reduced

    big = tmp_path / "big.jpg"
    Image.new("RGB", (4000, 3000), (90, 120, 30)).save(big, quality=80)
    with open_reduced(big, 200) as im:
        assert im.size == (500, 375)  # decoded at 1/8 scale (JPEG DCT scaling), not 4000 x 3000
    state = client.app.state.vpr
    made, computed = [], []
    real_make, real_compute = router.thumbnail_jpeg, state.compute
    monkeypatch.setattr(router, "thumbnail_jpeg", lambda *a: made.append(a[0]) or real_make(*a))

    async def compute(fn, what):
        computed.append(what)
        return await real_compute(fn, what)

    monkeypatch.setattr(state, "compute", compute)
    first = client.get("/v1/images/5/thumbnail")
    again = client.get("/v1/images/5/thumbnail")
    assert first.status_code == 200 and again.content == first.content
    assert len(made) == 1 and computed == ["thumbnail"]  # made once, in a slot; then from the cache
    assert max(Image.open(io.BytesIO(first.content)).size) <= 200
    # a database file that went missing is a clear 404, not a 500
    monkeypatch.setattr(state.index, "row", lambda pos: {"path": str(tmp_path / "gone.jpg"), "id": 6})
    r = client.get("/v1/images/6/thumbnail")
    assert r.status_code == 404 and "cannot be shown" in r.json()["detail"]


def test_an_addition_outside_the_utm_latitudes_is_a_422_the_schema_declares(client, city):
    photo = {"image": ("x.jpg", query_bytes(city, 3))}
    r = client.post("/v1/images", files=photo, data={"lat": "86", "lon": "13"})
    assert r.status_code == 422
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/v1/images"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    ref = body["$ref"].rsplit("/", 1)[-1]
    lat = schema["components"]["schemas"][ref]["properties"]["lat"]
    assert lat["anyOf"][0]["maximum"] == 84 and lat["anyOf"][0]["minimum"] == -80


def test_a_full_disk_answers_507_leaves_no_temporary_file_and_the_index_unchanged(
    client, index_copy, city, monkeypatch
):
    import errno
    import os

    real_fsync = os.fsync

    def full(fd):
        if "/live/" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    photo = {"image": ("x.jpg", query_bytes(city, 3))}
    r = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"})
    assert r.status_code == 507 and r.headers["content-type"] == "application/json"
    assert "cannot write (No space left on device); the index is unchanged" in r.json()["detail"]
    live = index_copy / "live"
    assert not [p for p in live.rglob("*") if p.is_file() and p.name != ".writer.lock"]
    monkeypatch.setattr(os, "fsync", real_fsync)  # space again: the next addition gets the next id
    r = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"})
    assert r.status_code == 201 and r.json()["id"] == 40
