"""Request-body cap enforced while streaming: 413 before the whole upload is read; 408 for a body that
trickles in slower than the read budget allows (a slow client holds no worker forever)."""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import HTTPException

WRITE_METHODS = (b"POST", b"DELETE", b"PUT", b"PATCH")
BODY_GRACE_S = 5.0  # a body's first seconds are not held to the minimum rate (a connection warming up)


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
    """Pure ASGI middleware over the uploads to a route that computes (queries, sequences, a session's
    frames, additions). Two bounds, neither of which a slow client can exhaust:

    - from the headers, before a byte of the body is read: 503 while the compute queue is full
      (`busy()`: max_concurrency + max_queue requests computing or waiting for a slot), so no body is
      received only to be refused (150 uploads of 15 MB had taken the server from 345 to 1,830 MB);
    - while bodies arrive: the bytes received and not yet answered, all uploads together, stay within
      max_bytes (503 past it). A trickling body holds the few bytes it sent, not a slot: 66 connections
      sending one byte every 5 s had kept every normal query at 503 when admission counted uploads.
    """

    def __init__(self, app, busy, max_bytes: int):
        self.app, self.busy, self.max_bytes = app, busy, max_bytes
        self.held = 0  # bytes of the bodies received by requests not yet answered

    async def __call__(self, scope, receive, send):
        if not (scope["type"] == "http" and scope.get("method") == "POST" and _computes(scope)):
            return await self.app(scope, receive, send)
        if (why := self.busy()) is not None:
            return await _json(send, 503, f"overloaded: {why}; retry shortly", [(b"retry-after", b"1")])
        mine = 0

        async def counted():
            nonlocal mine
            message = await receive()
            if message["type"] == "http.request":
                n = len(message.get("body", b""))
                if self.held + n > self.max_bytes:
                    raise HTTPException(
                        503,
                        f"overloaded: {self.held} bytes of uploads are being received (the limit is "
                        f"{self.max_bytes}); retry shortly",
                        headers={"Retry-After": "1"},
                    )
                self.held += n
                mine += n
            return message

        try:
            await self.app(scope, counted, send)
        finally:
            self.held -= mine


def _computes(scope) -> bool:
    path = scope.get("path", "")
    if path.startswith("/v1/sessions/") and path.endswith("/frames"):
        return True
    return any(path == p or path.startswith(p + "/") for p in COMPUTE_PATHS)


class BodyLimitMiddleware:
    """Pure ASGI middleware: refuses by Content-Length at once, and counts streamed bytes otherwise."""

    def __init__(self, app, max_bytes: int, body_timeout_s: float = 30.0, min_rate: float = 0.0):
        self.app, self.max_bytes, self.body_timeout_s = app, max_bytes, body_timeout_s
        self.min_rate = min_rate  # bytes per second a body must average after BODY_GRACE_S

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            return await self._too_large(send)
        received = 0
        start = time.monotonic()
        deadline = start + self.body_timeout_s

        def slow_at() -> float:
            """When the body falls below the minimum rate unless more of it arrives."""
            return start + max(BODY_GRACE_S, received / self.min_rate) if self.min_rate else float("inf")

        async def limited_receive():
            nonlocal received
            try:
                until = min(deadline, slow_at())
                message = await asyncio.wait_for(receive(), max(0.0, until - time.monotonic()))
            except TimeoutError:
                if time.monotonic() < deadline - 1e-3:
                    raise HTTPException(
                        408,
                        f"request body arriving at {received / (time.monotonic() - start):.0f} bytes/s, "
                        f"below the minimum of {self.min_rate:g} bytes/s",
                    ) from None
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
