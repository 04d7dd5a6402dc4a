"""Dependencies: the shared state, and the body of an uploaded image read within the limits."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, UploadFile

from .state import State


def get_state(request: Request) -> State:
    return request.app.state.vpr


StateDep = Annotated[State, Depends(get_state)]


NEEDS_TOKEN = "this server needs a token for changes: Authorization: Bearer <token>"


def authorised(header: str | None, token: str | None) -> bool:
    """Whether an Authorization header carries the token (scheme names are case-insensitive, RFC 7235);
    always when no token is configured."""
    if not token:
        return True
    scheme, _, credentials = (header or "").strip().partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(credentials.strip().encode(), token.encode())


def require_writer(request: Request) -> None:
    """Additions and deletions need the configured token (VPR_API_TOKEN); open when none is set.
    (`limits.WriteAuthMiddleware` refuses them before their body is read; this covers any route.)"""
    if not authorised(request.headers.get("authorization"), request.app.state.vpr.settings.api_token):
        raise HTTPException(401, NEEDS_TOKEN, headers={"WWW-Authenticate": "Bearer"})


WriterDep = Depends(require_writer)


MISSING_IMAGE = "missing the multipart field 'image'"


async def read_upload(image: UploadFile) -> bytes:
    """The uploaded bytes; an empty field is a clear 400 (a missing one: see the validation handler)."""
    data = await image.read()
    if not data:
        raise HTTPException(400, "the uploaded image is empty")
    return data
