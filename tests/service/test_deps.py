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
        # the scheme name is case-insensitive (RFC 7235)
        assert c.delete("/v1/images/2", headers={"Authorization": "bearer s3cret"}).status_code == 200
        assert c.delete("/v1/images/3", headers={"Authorization": "BEARER  s3cret"}).status_code == 200
        assert c.delete("/v1/images/4", headers={"Authorization": "Basic s3cret"}).status_code == 401


def test_an_unauthenticated_write_is_refused_before_its_body_is_read(index_copy):
    import asyncio

    from service.limits import WriteAuthMiddleware

    received, sent = [], []

    async def app(scope, receive, send):  # the service behind: would read the body
        received.append(await receive())

    async def receive():
        received.append("body read")
        return {"type": "http.request", "body": b"x" * 1000, "more_body": True}

    async def send(message):
        sent.append(message)

    auth = WriteAuthMiddleware(app, token="s3cret")
    headers = [(b"content-length", b"19922944"), (b"content-type", b"multipart/form-data; boundary=x")]
    scope = {"type": "http", "method": "POST", "path": "/v1/images", "headers": headers}
    asyncio.run(auth(scope, receive, send))
    assert received == [] and sent[0]["status"] == 401  # answered from the headers alone
    assert (b"www-authenticate", b"Bearer") in sent[0]["headers"]
    ok = {**scope, "headers": [*headers, (b"authorization", b"Bearer s3cret")]}
    asyncio.run(auth(ok, receive, send))
    assert received[0] == "body read"
    query = {**scope, "path": "/v1/query"}  # queries stay open
    asyncio.run(auth(query, receive, send))
    assert len(received) == 4
