"""POST /v1/query: where was this photo taken?"""

from __future__ import annotations

import json
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, HTTPException, UploadFile

from vpr.options import MAX_DEPTH, depth
from vpr.retrieval import SHORTLIST, TOP_K
from vpr.search import PRIOR_RADIUS_M
from vpr.serialize import result_to_dict
from vpr.shortlist import METHOD_ALIASES, METHODS

from ..deps import StateDep, read_upload
from ..schemas import QueryOut, errors

router = APIRouter(prefix="/v1", tags=["query"])


@router.post("/query", response_model=QueryOut, responses=errors(400, 408, 413, 415, 422, 503, 504))
async def query(
    state: StateDep,
    image: Annotated[UploadFile, File(description="query photo (JPEG, PNG or WebP)")],
    top_k: Annotated[int, Form(ge=1, le=100)] = TOP_K,
    method: Annotated[
        Literal[(*METHODS, *METHOD_ALIASES)], Form(description="netvlad: the old name of learned")
    ] = "fused",
    shortlist: Annotated[int, Form(ge=1, le=500)] = SHORTLIST,
    rerank: Annotated[bool, Form()] = True,
    lat: Annotated[float | None, Form(ge=-90, le=90)] = None,
    lon: Annotated[float | None, Form(ge=-180, le=180)] = None,
    radius_m: Annotated[float, Form(gt=0, le=20_000_000)] = PRIOR_RADIUS_M,
    options: Annotated[
        str | None,
        Form(
            max_length=4096,
            description='this query\'s query options (vpr.options) as JSON, e.g. {"tiebreak": {"margin_sigma": 2}}',
        ),
    ] = None,
    pose: Annotated[
        bool | None,
        Form(
            description="the camera's 6-DoF pose in the index's 3D model (`vpr index --sfm`); default: when the "
            "index has a model"
        ),
    ] = None,
) -> dict:
    if (lat is None) != (lon is None):
        raise HTTPException(422, "a position prior needs both lat and lon")
    # resolved once: a bad option fails here, before the upload is read, and the query reuses the result
    opts = state.retriever.options.with_overrides(_options(options))
    prior = (lat, lon, radius_m) if lat is not None else None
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
                options=opts,
                pose=state.index.scene is not None if pose is None else pose,
            )
            return result_to_dict(res, state.index)

    out = await state.compute(run, "query")
    for stage, ms in out["timings_ms"].items():
        state.metrics.observe(stage, ms)
    return out


def _options(text: str | None) -> dict | None:
    if not text:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise HTTPException(422, f"options: not valid JSON ({exc})") from None
    except RecursionError:
        value = None
    if value is None or depth(value) > MAX_DEPTH:
        raise HTTPException(422, f"options: nested more than {MAX_DEPTH} levels deep") from None
    if not isinstance(value, dict):
        raise HTTPException(422, "options: expected a JSON object of query options")
    return value
