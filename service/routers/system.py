"""Health, readiness, index description and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from vpr.retrieval import METHODS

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
    problem = state.index.backend.problem()
    if problem is not None:  # e.g. the Milvus server is unreachable: take this replica out of rotation
        return JSONResponse({"status": "backend unavailable", "detail": problem}, status_code=503)
    return {"status": "ready", "index_version": state.index.version, "images": len(state.index)}


@router.get("/v1/index", response_model=IndexOut)
def index_info(state: StateDep) -> dict:
    idx = state.index
    return {
        "version": idx.version,
        "images": len(idx),
        "base_images": idx.num_base,
        "added": len(idx.live.rows),
        "removed": len(idx.live.removed),
        "methods": [m for m in METHODS if m != "netvlad" or idx.netvlad is not None],
        "backend": idx.backend.describe(),
        "configuration": idx.conf,
        "created": idx.manifest.get("created", ""),
    }


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(state: StateDep) -> str:
    idx = state.index
    size = sum(f["bytes"] for f in idx.manifest["files"].values())
    return state.metrics.render(
        {
            "vpr_index_images": len(idx),
            "vpr_index_bytes": size,
            "vpr_index_added_images": len(idx.live.rows),
            "vpr_index_removed_images": len(idx.live.removed),
        }
    )
