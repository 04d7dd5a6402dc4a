"""Sequences: POST /v1/query/sequence (several frames in order) and streaming sessions (POST
/v1/sessions, then POST /v1/sessions/{id}/frames one frame at a time)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, Path, UploadFile
from fastapi.responses import Response

from vpr.errors import ImageError
from vpr.images import image_size
from vpr.sequence import answer_frame

from ..deps import StateDep, read_upload
from ..schemas import FrameOut, SequenceOut, SessionOut, errors

router = APIRouter(prefix="/v1", tags=["sequences"])

Length = Annotated[int, Form(ge=1, le=100, description="frames matched together (L)")]
TopK = Annotated[int, Form(ge=1, le=100)]
SessionId = Annotated[str, Path(max_length=64, description="session id from POST /v1/sessions")]


def _frame(state, stream, data: bytes, filename: str, top_k: int) -> dict:
    """Decode one frame under the limits and match it as the stream's next frame."""
    settings = state.settings
    image, decode_ms = state.retriever.decode(data, filename, settings.max_pixels, settings.allowed_formats)
    out = answer_frame(state.retriever, stream, image, top_k)
    out["timings_ms"] = {"decode": round(decode_ms, 2), **out["timings_ms"]}
    for stage, ms in out["timings_ms"].items():
        state.metrics.observe(stage, ms)
    return out


def check_request_pixels(images: list[tuple[str, bytes]], budget: int) -> None:
    """413 when the images of one request decode to more than budget pixels (read from their headers)."""
    total = 0
    for name, data in images:
        try:
            w, h = image_size(data, name)
        except ImageError:
            continue  # not an image: its own decode says so, naming the frame, in order
        total += w * h
    if total > budget:
        raise HTTPException(
            413,
            f"{len(images)} frames of {total} pixels in all exceed the limit of {budget} pixels per request "
            "(VPR_MAX_REQUEST_PIXELS); send smaller frames or fewer per request",
        )


@router.post(
    "/query/sequence", response_model=SequenceOut, responses=errors(400, 408, 413, 415, 422, 503, 504)
)
async def query_sequence(
    state: StateDep,
    image: Annotated[list[UploadFile], File(description="the frames, in the order they were taken")],
    length: Length = 10,
    top_k: TopK = 10,
) -> dict:
    """Match frames as a sequence: each frame together with the length-1 before it (SeqSLAM-style),
    answered frame by frame with the best matches by sequence score."""
    limit = state.settings.max_sequence_frames
    if len(image) > limit:
        raise HTTPException(
            422,
            f"{len(image)} frames: at most {limit} per request; stream longer runs through POST /v1/sessions",
        )
    frames = [(f.filename or f"frame {i}", await read_upload(f)) for i, f in enumerate(image, 1)]
    check_request_pixels([(name, data) for name, data in frames], state.settings.max_request_pixels)

    def run() -> dict:
        with state.lock.read():
            stream = state.sessions.matcher(state.index).stream(length)
            answers = []
            for i, (name, data) in enumerate(frames, 1):
                try:
                    answers.append({"filename": name, **_frame(state, stream, data, name, top_k)})
                except ImageError as exc:
                    raise ImageError(f"frame {i}: {exc}", exc.status) from None
            return {"frames": answers, "index_version": state.index.version}

    return await state.compute(run, "sequence query")


@router.post("/sessions", response_model=SessionOut, status_code=201, responses=errors(422, 429))
async def open_session(state: StateDep, length: Length = 10) -> dict:
    """Open a streaming session: send its frames one at a time to /v1/sessions/{id}/frames."""
    sid, _ = state.sessions.open(length)
    return {
        "id": sid,
        "sequence_length": length,
        "idle_expiry_s": state.settings.session_ttl_s,
        "frames_url": f"/v1/sessions/{sid}/frames",
    }


@router.post(
    "/sessions/{sid}/frames",
    response_model=FrameOut,
    responses=errors(400, 404, 408, 413, 415, 422, 503, 504),
)
async def session_frame(
    state: StateDep,
    sid: SessionId,
    image: Annotated[UploadFile, File(description="the session's next frame")],
    top_k: TopK = 10,
) -> dict:
    """The next frame of a session: the current best matches by sequence score over its last frames."""
    session = state.sessions.get(sid)
    data = await read_upload(image)

    def run() -> dict:
        with state.lock.read(), session.lock:
            stream, restarted = state.sessions.frame_stream(session, state.index)
            out = _frame(state, stream, data, image.filename or "frame", top_k)
            return {**out, "restarted": restarted}

    out = await state.compute(run, "frame")
    state.sessions.touch(session)  # only an answered frame renews the session
    return out


@router.delete("/sessions/{sid}", status_code=204, responses=errors(404))
async def close_session(state: StateDep, sid: SessionId) -> Response:
    state.sessions.close(sid)
    return Response(status_code=204)
