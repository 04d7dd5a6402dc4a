"""service.routers.query: POST /v1/query, priors, bad uploads and parameters."""

import cv2
import numpy as np
import pytest

from tests.helpers import png_header_bomb, query_bytes, query_paths


def test_query(client, city):
    r = client.post(
        "/v1/query",
        files={"image": ("q.jpg", query_bytes(city, 7), "image/jpeg")},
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
            files={"image": ("q.jpg", query_bytes(city, 7))},
            data={"method": method, "rerank": "false"},
        )
        assert r.status_code == 200 and r.json()["matches"][0]["id"] == 7 and r.json()["estimate"] is None


def test_position_prior_restricts_candidates(client, city):
    far = client.post(
        "/v1/query",
        files={"image": ("q.jpg", query_bytes(city, 7))},
        data={"lat": "10", "lon": "10", "radius_m": "100"},
    )
    assert far.status_code == 200 and far.json()["matches"] == []
    row = client.get("/v1/images/7").json()
    near = client.post(
        "/v1/query",
        files={"image": ("q.jpg", query_bytes(city, 7))},
        data={"lat": str(row["lat"]), "lon": str(row["lon"]), "radius_m": "40"},
    )
    ids = [m["id"] for m in near.json()["matches"]]
    assert ids[0] == 7 and len(ids) <= 3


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
        payload = query_bytes(city, 0)[:300]
    elif payload == "bomb":
        payload = png_header_bomb()
    files = None if payload is None else {"image": ("x.jpg", payload)}
    r = client.post("/v1/query", files=files)
    assert r.status_code == status, r.text
    assert re.search(message, r.json()["detail"]), r.json()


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
    r = client.post("/v1/query", files={"image": ("q.jpg", query_bytes(city, 0))}, data=data)
    assert r.status_code == 422, (data, r.text)


@pytest.mark.parametrize("h, w", [(1, 20000), (8, 640), (640, 8), (32, 4000)])
def test_extreme_aspect_ratios_are_answered_never_a_500(client, h, w):
    rng = np.random.default_rng(h * w)
    img = cv2.imencode(".png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))[1].tobytes()
    r = client.post("/v1/query", files={"image": ("sliver.png", img)})
    assert r.status_code == 200, r.text
    r = client.post("/v1/images", files={"image": ("sliver.png", img)}, data={"lat": "55.7", "lon": "13.2"})
    assert r.status_code in (201, 422), r.text  # described, or refused for having no local features


@pytest.mark.parametrize("ext", ["tif", "heic"])
def test_the_service_reads_the_formats_the_cli_reads(client, city, ext, tmp_path):
    import pillow_heif
    from PIL import Image

    pillow_heif.register_heif_opener()
    path = tmp_path / f"q.{ext}"
    Image.open(query_paths(city)[7]).save(path, quality=95)
    r = client.post("/v1/query", files={"image": (path.name, path.read_bytes())})
    assert r.status_code == 200, r.text
    assert r.json()["matches"][0]["id"] == 7


def test_a_querys_options_over_http(client, city):
    files = {"image": ("q.jpg", query_bytes(city, 4))}
    # nothing decisive for RootSIFT and every top candidate a near-tie: XFeat matches them, unless told not to
    forced = '{"verification": {"min_inliers": 100000}, "tiebreak": {"margin_sigma": 50%s}}'
    on = client.post("/v1/query", files=files, data={"options": forced % ""}).json()["matches"]
    off = client.post("/v1/query", files=files, data={"options": forced % ', "enabled": false'}).json()[
        "matches"
    ]
    assert on[0]["id"] == 4 and all(m["xfeat_inliers"] is not None for m in on[:5])
    assert all(m.get("xfeat_inliers") is None for m in off)
    for text, message in (
        ("{nope", "options: not valid JSON"),
        ("[1]", "options: expected a JSON object"),
        ('{"tiebreak": {"margin_sigma": -1}}', "query.tiebreak.margin_sigma must be"),
    ):
        r = client.post("/v1/query", files=files, data={"options": text})
        assert r.status_code in (400, 422) and message in r.json()["detail"], r.text
    assert client.post("/v1/query", files=files, data={"method": "netvlad"}).json()["matches"][0]["id"] == 4
