"""Operations on the served index: its background compaction (service.compaction)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from ..deps import StateDep, WriterDep
from ..schemas import errors

router = APIRouter(prefix="/v1/admin", tags=["admin"])


@router.post("/compact", status_code=202, dependencies=[WriterDep], responses=errors(401))
def compact(state: StateDep):
    """Fold the live additions and removals into a new version now, in the background (queries and
    writes go on; the service swaps to the new version when it is ready). 202 with the status; `started`
    is false when one was running already or there is nothing to fold."""
    why = state.compactor.nothing_to_fold()
    started = why is None and state.compactor.start("asked for (POST /v1/admin/compact)")
    if why is None and not started:
        why = "a compaction is running already"
    return JSONResponse(
        {"started": started, **({"reason": why} if why else {}), **state.compactor.status()}, status_code=202
    )


@router.get("/compact", dependencies=[WriterDep], responses=errors(401))
def compaction_status(state: StateDep) -> dict:
    """Whether a compaction runs, the live changes not yet folded, the last compaction's outcome."""
    return state.compactor.status()
