"""service.main: the app's headers, what serving imports."""

import pytest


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


def test_page_headers_and_learned_method_listed(client):
    page = client.get("/")
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "object-src 'none'" in csp
    assert "learned" in client.get("/v1/index").json()["methods"]
    # made-up HTTP methods do not become metric labels
    client.request("BREW", "/v1/query")
    assert 'method="BREW"' not in client.get("/metrics").text


def test_favicon_and_map_tiles_only_from_the_configured_server(index_copy):
    from fastapi.testclient import TestClient
    from pydantic import ValidationError

    from service.config import Settings
    from service.main import create_app

    with TestClient(create_app(Settings(index=str(index_copy)))) as client:
        assert client.get("/static/favicon.svg").status_code == 200
        assert client.get("/v1/index").json()["tile_url"] is None
        assert "img-src 'self' blob: data:;" in client.get("/").headers["content-security-policy"]
    tiles = "https://tiles.example.org/{z}/{x}/{y}.png"
    with TestClient(create_app(Settings(index=str(index_copy), tile_url=tiles))) as c:
        assert c.get("/v1/index").json()["tile_url"] == tiles
        assert (
            "img-src 'self' blob: data: https://tiles.example.org;"
            in c.get("/").headers["content-security-policy"]
        )
    with pytest.raises(ValidationError, match=r"must be an http\(s\) URL template with \{z\}"):
        Settings(index="x", tile_url="tiles.example.org/{z}")


def test_every_answer_but_the_api_docs_carries_the_security_headers_once_and_is_counted(client):
    for path in ("/", "/v1/index", "/static/app.js", "/no/such/page"):
        r = client.get(path)
        assert r.headers.get_list("x-content-type-options") == ["nosniff"], path
        assert len(r.headers.get_list("content-security-policy")) == 1, path
        assert "default-src 'self'" in r.headers["content-security-policy"], path
    assert "content-security-policy" not in client.get("/docs").headers  # Swagger UI loads from its CDN
    bad = client.post("/v1/query", files={"image": ("q.jpg", b"not an image")})
    assert bad.status_code == 415 and bad.headers["x-content-type-options"] == "nosniff"
    text = client.get("/metrics").text
    assert 'vpr_requests_total{method="GET",route="unmatched",status="404"} 1.0' in text
    assert 'vpr_requests_total{method="POST",route="/v1/query",status="415"} 1.0' in text
    assert 'vpr_requests_total{method="GET",route="/v1/index",status="200"} 1.0' in text
