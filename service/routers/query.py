"""POST /v1/query: where was this photo taken?"""

from __future__ import annotations

import asyncio
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, HTTPException, UploadFile
from fastapi.concurrency import run_in_threadpool

from vpr.serialize import result_to_dict

from ..deps import StateDep, read_upload
from ..schemas import QueryOut

router = APIRouter(prefix="/v1", tags=["query"])


@router.post("/query", response_model=QueryOut)
async def query(
    state: StateDep,
    image: Annotated[UploadFile | None, File(description="query photo (JPEG, PNG or WebP)")] = None,
    top_k: Annotated[int, Form(ge=1, le=100)] = 10,
    method: Annotated[Literal["bovw", "vlad", "netvlad", "fused"], Form()] = "fused",
    shortlist: Annotated[int, Form(ge=1, le=500)] = 50,
    rerank: Annotated[bool, Form()] = True,
    lat: Annotated[float | None, Form(ge=-90, le=90)] = None,
    lon: Annotated[float | None, Form(ge=-180, le=180)] = None,
    radius_m: Annotated[float, Form(gt=0, le=20_000_000)] = 1000.0,
) -> dict:
    if (lat is None) != (lon is None):
        raise HTTPException(422, "a position prior needs both lat and lon")
    limit = state.settings.max_concurrency + state.settings.max_queue
    if state.pending >= limit:
        raise HTTPException(
            503,
            f"overloaded: {state.pending} queries in flight or waiting; retry shortly",
            headers={"Retry-After": "1"},
        )
    state.pending += 1
    try:
        return await _run_query(
            state, image, method, top_k, shortlist, rerank, (lat, lon, radius_m) if lat is not None else None
        )
    finally:
        state.pending -= 1


async def _run_query(state, image, method, top_k, shortlist, rerank, prior) -> dict:
    async with state.slots:
        data = await read_upload(image)

        def run() -> dict:
            with state.lock.read():
                res = state.retriever.query_bytes(
                    data,
                    image.filename or "upload",
                    state.settings.max_pixels,
                    state.settings.allowed_formats,
                    method=method,
                    top_k=top_k,
                    shortlist=shortlist,
                    rerank=rerank,
                    prior=prior,
                )
                return result_to_dict(res, state.index)

        try:
            out = await asyncio.wait_for(run_in_threadpool(run), state.settings.request_timeout_s)
        except TimeoutError:
            raise HTTPException(
                504, f"query exceeded the time budget of {state.settings.request_timeout_s} s"
            ) from None
    for stage, ms in out["timings_ms"].items():
        state.metrics.observe(stage, ms)
    return out
