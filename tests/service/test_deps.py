"""service.deps: the writer token."""

from fastapi.testclient import TestClient

from service.config import Settings
from service.main import create_app
from tests.helpers import query_bytes


def test_writes_need_the_token_when_one_is_set(index_copy, city):
    settings = Settings(index=str(index_copy), api_token="s3cret")
    with TestClient(create_app(settings)) as c:
        photo = {"image": ("x.jpg", query_bytes(city, 3))}
        r = c.post("/v1/images", files=photo, data={"lat": "55.8", "lon": "13.3"})
        assert r.status_code == 401 and "Authorization: Bearer" in r.json()["detail"]
        assert c.delete("/v1/images/1", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.delete("/v1/images/1", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.post("/v1/query", files=photo).status_code == 200  # queries stay open
