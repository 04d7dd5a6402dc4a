"""Health, readiness, index description and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from vpr.shortlist import supported_methods

from ..deps import StateDep
from ..schemas import IndexOut, errors

router = APIRouter(tags=["system"])


@router.get("/healthz")
def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", responses=errors(503))
def readyz(request: Request):
    state = getattr(request.app.state, "vpr", None)
    if state is None:
        return JSONResponse({"status": "loading"}, status_code=503)
    problem = state.index.problem()
    if problem is not None:  # e.g. the Milvus server is unreachable: take this replica out of rotation
        return JSONResponse({"status": "backend unavailable", "detail": problem}, status_code=503)
    return {"status": "ready", "index_version": state.index.version, "images": len(state.index)}


@router.get("/v1/index", response_model=IndexOut)
def index_info(state: StateDep) -> dict:
    info = state.index.summary()
    methods = list(supported_methods(state.index))
    keys = (
        "version",
        "images",
        "base_images",
        "added",
        "removed",
        "backend",
        "configuration",
        "created",
        "scene",
    )
    return {**{k: info[k] for k in keys}, "methods": methods, "tile_url": state.settings.tile_url}


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(state: StateDep) -> str:
    info = state.index.summary()
    return state.metrics.render(
        {
            "vpr_index_images": info["images"],
            "vpr_index_bytes": info["bytes"],
            "vpr_index_added_images": info["added"],
            "vpr_index_removed_images": info["removed"],
        }
    )
