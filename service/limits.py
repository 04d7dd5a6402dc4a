"""Request-body cap enforced while streaming: 413 before the whole upload is read; 408 for a body that
trickles in slower than the read budget allows (a slow client holds no worker forever)."""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import HTTPException

WRITE_METHODS = (b"POST", b"DELETE", b"PUT", b"PATCH")


class WriteAuthMiddleware:
    """Pure ASGI middleware: a change to the index (a write method under /v1/images) without the token is
    answered 401 from its headers, before a byte of its body is read (a 19 MiB upload is not received
    to be refused)."""

    def __init__(self, app, token: str | None):
        self.app, self.token = app, token

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and self.token and _is_write(scope):
            from .deps import NEEDS_TOKEN, authorised

            header = dict(scope.get("headers", [])).get(b"authorization", b"").decode("latin-1")
            if not authorised(header, self.token):
                return await _json(send, 401, NEEDS_TOKEN, [(b"www-authenticate", b"Bearer")])
        return await self.app(scope, receive, send)


def _is_write(scope) -> bool:
    method = scope.get("method", "").encode()
    return method in WRITE_METHODS and scope.get("path", "").startswith(("/v1/images", "/v1/admin"))


async def _json(send, status: int, detail: str, headers: list | None = None) -> None:
    """A JSON error answer that closes the connection (the client may still be sending its body)."""
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


COMPUTE_PATHS = ("/v1/query", "/v1/images")  # uploads that take a compute slot (the sequence routes too)


class AdmissionMiddleware:
    """Pure ASGI middleware: an upload to a route that computes is admitted before a byte of its body is
    read, only while fewer than max_concurrency + max_queue such requests are admitted; the others get
    503 from their headers. So the bodies held at once are at most that many times the body limit (150
    uploads of 15 MB had taken the server from 345 to 1,830 MB, 82 of them read only to be refused)."""

    def __init__(self, app, limit: int):
        self.app, self.limit, self.admitted = app, limit, 0

    async def __call__(self, scope, receive, send):
        if not (scope["type"] == "http" and scope.get("method") == "POST" and _computes(scope)):
            return await self.app(scope, receive, send)
        if self.admitted >= self.limit:
            detail = f"overloaded: {self.admitted} uploads admitted; retry shortly"
            return await _json(send, 503, detail, [(b"retry-after", b"1")])
        self.admitted += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.admitted -= 1


def _computes(scope) -> bool:
    path = scope.get("path", "")
    return any(path == p or path.startswith(p + "/") for p in COMPUTE_PATHS)


class BodyLimitMiddleware:
    """Pure ASGI middleware: refuses by Content-Length at once, and counts streamed bytes otherwise."""

    def __init__(self, app, max_bytes: int, body_timeout_s: float = 30.0):
        self.app, self.max_bytes, self.body_timeout_s = app, max_bytes, body_timeout_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            return await self._too_large(send)
        received = 0
        deadline = time.monotonic() + self.body_timeout_s

        async def limited_receive():
            nonlocal received
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise HTTPException(
                    408, f"request body not received within {self.body_timeout_s} s"
                ) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    # raised inside the route's body parsing, so FastAPI answers it as a 413
                    raise HTTPException(413, self._detail())
            return message

        await self.app(scope, limited_receive, send)

    def _detail(self) -> str:
        return f"upload larger than the limit of {self.max_bytes} bytes"

    async def _too_large(self, send):
        await _json(send, 413, self._detail())
