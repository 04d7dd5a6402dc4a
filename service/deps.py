"""Dependencies: the shared state, and the body of an uploaded image read within the limits."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, UploadFile

from .state import State


def get_state(request: Request) -> State:
    return request.app.state.vpr


StateDep = Annotated[State, Depends(get_state)]


def require_writer(request: Request) -> None:
    """Additions and deletions need the configured token (VPR_API_TOKEN); open when none is set."""
    token = request.app.state.vpr.settings.api_token
    if not token:
        return
    given = request.headers.get("authorization", "")
    if not hmac.compare_digest(given.encode(), f"Bearer {token}".encode()):
        raise HTTPException(401, "this server needs a token for changes: Authorization: Bearer <token>")


WriterDep = Depends(require_writer)


MISSING_IMAGE = "missing the multipart field 'image'"


async def read_upload(image: UploadFile) -> bytes:
    """The uploaded bytes; an empty field is a clear 400 (a missing one: see the validation handler)."""
    data = await image.read()
    if not data:
        raise HTTPException(400, "the uploaded image is empty")
    return data
