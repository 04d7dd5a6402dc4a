"""service.limits: the upload size cap while streaming."""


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
