"""service.routers.system: health, readiness, /v1/index, /metrics."""

from tests.helpers import query_bytes


def test_system_endpoints(client, city):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["status"] == "ready"
    info = client.get("/v1/index").json()
    assert (
        info["images"] == 40
        and "fused" in info["methods"]
        and info["configuration"]["features"]["name"] == "rootsift"
    )
    client.post("/v1/query", files={"image": ("q.jpg", query_bytes(city, 2))})
    text = client.get("/metrics").text
    assert 'vpr_requests_total{method="POST",route="/v1/query",status="200"} 1.0' in text
    assert (
        'vpr_stage_latency_ms_bucket{le="+Inf",stage="extract"} 1.0' in text
        and "vpr_index_images 40.0" in text
    )
    assert (
        "process_resident_memory_bytes" in text and "process_open_fds" in text
    )  # what operators graph first
    assert client.get("/docs").status_code == 200 and "/v1/query" in client.get("/openapi.json").text
    page = client.get("/")
    assert page.status_code == 200 and "Drop a photo" in page.text
    assert client.get("/static/app.js").status_code == 200
    pos = client.get("/v1/positions").json()["positions"]
    assert len(pos) == 40 and pos[0][0] == 0
