"""The HTTP service through FastAPI's TestClient: every endpoint and every bad input."""

import io
import shutil
import struct
import zlib

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import ExifTags, Image

from service.config import Settings
from service.main import create_app
from vpr.index import Index


@pytest.fixture()
def index_copy(city_index, tmp_path):
    dst = tmp_path / "index"
    shutil.copytree(city_index, dst)
    return dst


@pytest.fixture()
def client(index_copy):
    with TestClient(
        create_app(Settings(index=str(index_copy), max_upload_bytes=2_000_000, max_pixels=5_000_000))
    ) as c:
        yield c


def _query_bytes(city, i):
    return sorted((city / "images" / "test" / "queries").glob("*.jpg"))[i].read_bytes()


def test_query(client, city):
    r = client.post(
        "/v1/query",
        files={"image": ("q.jpg", _query_bytes(city, 7), "image/jpeg")},
        data={"top_k": "3", "method": "fused"},
    )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["matches"][0]["id"] == 7 and out["matches"][0]["inliers"] >= 30 and len(out["matches"]) == 3
    assert out["estimate"]["confidence"] > 0.5 and out["matches"][0]["distance_m"] < 15
    assert out["index_version"] == "v0001" and out["timings_ms"]["extract"] > 0
    for method in ("bovw", "vlad"):
        r = client.post(
            "/v1/query",
            files={"image": ("q.jpg", _query_bytes(city, 7))},
            data={"method": method, "rerank": "false"},
        )
        assert r.status_code == 200 and r.json()["matches"][0]["id"] == 7 and r.json()["estimate"] is None


def test_position_prior_restricts_candidates(client, city):
    far = client.post(
        "/v1/query",
        files={"image": ("q.jpg", _query_bytes(city, 7))},
        data={"lat": "10", "lon": "10", "radius_m": "100"},
    )
    assert far.status_code == 200 and far.json()["matches"] == []
    row = client.get("/v1/images/7").json()
    near = client.post(
        "/v1/query",
        files={"image": ("q.jpg", _query_bytes(city, 7))},
        data={"lat": str(row["lat"]), "lon": str(row["lon"]), "radius_m": "40"},
    )
    ids = [m["id"] for m in near.json()["matches"]]
    assert ids[0] == 7 and len(ids) <= 3


def _png_header_bomb(w=8000, h=8000) -> bytes:
    """A small PNG whose header claims 64 Mpx: must be refused before decoding."""

    def chunk(kind, data):
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    raw = zlib.compress(b"\x00" * (w // 8 + 1) * 64)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0))
        + chunk(b"IDAT", raw)
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    "payload, status, message",
    [
        (None, 400, "missing the multipart field 'image'"),
        (b"", 400, "empty"),
        (b"this is plain text, not a picture", 415, "unsupported image format"),
        (b"GIF89a" + bytes(64), 415, "unsupported image format"),
        ("truncated", 400, "not a readable image|truncated or corrupt"),
        ("bomb", 413, "exceeds the limit"),
    ],
)
def test_bad_uploads(client, city, payload, status, message):
    import re

    if payload == "truncated":
        payload = _query_bytes(city, 0)[:300]
    elif payload == "bomb":
        payload = _png_header_bomb()
    files = None if payload is None else {"image": ("x.jpg", payload)}
    r = client.post("/v1/query", files=files)
    assert r.status_code == status, r.text
    assert re.search(message, r.json()["detail"]), r.json()


def test_upload_size_cap(client):
    r = client.post("/v1/query", files={"image": ("big.jpg", b"\xff\xd8\xff" + bytes(3_000_000))})
    assert r.status_code == 413 and "larger than the limit" in r.json()["detail"]

    def chunks():  # no Content-Length: the cap is enforced while streaming
        yield b'--b\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"\r\n\r\n'
        for _ in range(40):
            yield bytes(100_000)

    r = client.post(
        "/v1/query", content=chunks(), headers={"content-type": "multipart/form-data; boundary=b"}
    )
    assert r.status_code == 413


@pytest.mark.parametrize(
    "data",
    [
        {"top_k": "0"},
        {"top_k": "abc"},
        {"method": "magic"},
        {"shortlist": "9999"},
        {"lat": "100", "lon": "0"},
        {"lat": "55.7"},
        {"radius_m": "-5", "lat": "1", "lon": "1"},
    ],
)
def test_out_of_range_parameters(client, city, data):
    r = client.post("/v1/query", files={"image": ("q.jpg", _query_bytes(city, 0))}, data=data)
    assert r.status_code == 422, (data, r.text)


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
    q = _query_bytes(city, 3)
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
    nogps = cv2.imencode(".jpg", cv2.imdecode(np.frombuffer(_query_bytes(city, 1), np.uint8), 1))[1].tobytes()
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


def test_system_endpoints(client, city):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["status"] == "ready"
    info = client.get("/v1/index").json()
    assert (
        info["images"] == 40
        and "fused" in info["methods"]
        and info["configuration"]["features"]["name"] == "rootsift"
    )
    client.post("/v1/query", files={"image": ("q.jpg", _query_bytes(city, 2))})
    text = client.get("/metrics").text
    assert 'vpr_requests_total{method="POST",route="/v1/query",status="200"} 1' in text
    assert (
        'vpr_stage_latency_ms_bucket{stage="extract",le="+Inf"} 1' in text and "vpr_index_images 40" in text
    )
    assert client.get("/docs").status_code == 200 and "/v1/query" in client.get("/openapi.json").text
    page = client.get("/")
    assert page.status_code == 200 and "Drop a photo" in page.text
    assert client.get("/static/app.js").status_code == 200
    pos = client.get("/v1/positions").json()["positions"]
    assert len(pos) == 40 and pos[0][0] == 0


def test_bad_input_never_corrupts_the_index(client, index_copy, city):
    for payload in (b"", b"junk", _png_header_bomb()):
        client.post("/v1/images", files={"image": ("x.png", payload)}, data={"lat": "1", "lon": "1"})
    client.post("/v1/query", files={"image": ("x.png", b"junk")})
    index = Index.load(index_copy)
    assert len(index) == 40 and index.live.seq == 0


def test_serving_path_does_not_import_torch(index_copy, city):
    import subprocess
    import sys

    code = (
        "import sys; from fastapi.testclient import TestClient; from service.main import create_app; "
        "from service.config import Settings; "
        f"c = TestClient(create_app(Settings(index={str(index_copy)!r}))); c.__enter__(); "
        f"r = c.post('/v1/query', files={{'image': ('q.jpg', open({str(min((city / 'images' / 'test' / 'queries').glob('*.jpg')))!r}, 'rb').read())}}); "
        "assert r.status_code == 200; print('torch' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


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


def test_page_headers_and_learned_method_listed(client):
    page = client.get("/")
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "object-src 'none'" in csp
    assert "netvlad" in client.get("/v1/index").json()["methods"]
    # made-up HTTP methods do not become metric labels
    client.request("BREW", "/v1/query")
    assert 'method="BREW"' not in client.get("/metrics").text


def test_writes_need_the_token_when_one_is_set(index_copy, city):
    settings = Settings(index=str(index_copy), api_token="s3cret")
    with TestClient(create_app(settings)) as c:
        photo = {"image": ("x.jpg", _query_bytes(city, 3))}
        r = c.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"})
        assert r.status_code == 401 and "Authorization: Bearer" in r.json()["detail"]
        assert c.delete("/v1/images/1", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.delete("/v1/images/1", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.post("/v1/query", files=photo).status_code == 200  # queries stay open


def test_a_retried_add_with_its_idempotency_key_returns_the_first_id(client, city):
    photo = {"image": ("x.jpg", _query_bytes(city, 3))}
    headers = {"Idempotency-Key": "upload-7f3a"}
    first = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"}, headers=headers)
    again = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"}, headers=headers)
    assert first.status_code == 201 and again.json()["id"] == first.json()["id"]
    other = client.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"})
    assert other.json()["id"] == first.json()["id"] + 1
    assert client.get("/v1/index").json()["images"] == 42
