"""Add, inspect and remove database images without a rebuild (durable before acknowledged)."""

from __future__ import annotations

import threading
from typing import Annotated

from fastapi import APIRouter, File, Form, Header, HTTPException, Path, Query, UploadFile
from fastapi.responses import Response

from vpr.errors import ImageError
from vpr.images import thumbnail_jpeg
from vpr.index import additions
from vpr.runtime import check_deadline

from ..deps import StateDep, WriterDep, read_upload
from ..schemas import AddedOut, ImageOut, errors

router = APIRouter(prefix="/v1", tags=["images"])


# image ids are SQLite integers: anything outside int64 is a 422, never an OverflowError (a 500)
ImageId = Annotated[int, Path(ge=0, le=2**63 - 1, description="image id")]


@router.post(
    "/images",
    response_model=AddedOut,
    status_code=201,
    dependencies=[WriterDep],
    responses=errors(400, 401, 408, 413, 415, 422, 503, 504),
)
async def add_image(
    state: StateDep,
    image: Annotated[UploadFile, File(description="geotagged photo")],
    # an addition is stored with its UTM coordinates, which cover latitudes -80 to 84 (not the poles)
    lat: Annotated[
        float | None, Form(ge=-80, le=84, description="degrees, -80 to 84 (the UTM range)")
    ] = None,
    lon: Annotated[float | None, Form(ge=-180, le=180)] = None,
    heading: Annotated[float | None, Form(ge=0, le=360)] = None,
    name: Annotated[str | None, Form(max_length=255)] = None,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> dict:
    if (earlier := _earlier_answer(state, idempotency_key)) is not None:
        return earlier  # a retry: the first answer
    data = await read_upload(image)
    if (lat is None) != (lon is None):
        raise HTTPException(422, "give both lat and lon, or neither (then the EXIF GPS is used)")

    committing = threading.Event()

    def run() -> dict:
        source = image.filename or "upload"
        new = additions.prepare(
            state.index,
            data,
            source,
            name or source,
            None if lat is None else (lat, lon),
            heading,
            idempotency_key,
            state.settings.max_pixels,
            state.settings.allowed_formats,
            hint="send lat and lon",
        )
        with state.lock.write():
            if (earlier := _earlier_answer(state, idempotency_key)) is not None:
                return earlier  # the same key raced in while this one computed
            committing.set()  # from here the answer waits for the outcome (State.compute) ...
            check_deadline("the addition is written")  # ... and an addition out of time is never made
            image_id = state.index.add_prepared(new, data)
        state.compactor.maybe()
        return {"id": image_id, "num_keypoints": len(new.features.kpts)}

    return await state.compute(run, "addition", committing)


def _earlier_answer(state, key: str | None) -> dict | None:
    """The answer of the addition already made with this idempotency key, if any."""
    done = None if key is None else state.index.added_with_key(key)
    return None if done is None else {"id": done, "num_keypoints": state.index.num_keypoints(done)}


def _row(state, image_id: int) -> dict:
    row = state.index.get(image_id)
    if row is None:
        raise HTTPException(404, f"no image with id {image_id}")
    return row


@router.get("/images/{image_id}", response_model=ImageOut, responses=errors(404, 422))
def get_image(state: StateDep, image_id: ImageId) -> dict:
    row = _row(state, image_id)
    return {**row, "added": state.index.is_added(image_id)}


@router.get(
    "/images/{image_id}/thumbnail",
    responses={200: {"content": {"image/jpeg": {}}}, **errors(404, 422)},
)
async def thumbnail(state: StateDep, image_id: ImageId) -> Response:
    """Made once per image and kept (State.thumbnails), from a reduced decode, in a compute slot like any
    other decode: many requests for large photos cannot hold more memory than the slots allow."""
    row = _row(state, image_id)
    key = (image_id, row["path"])
    data = state.thumbnails.get(key)
    if data is None:
        settings = state.settings

        def make() -> bytes:
            try:
                return thumbnail_jpeg(row["path"], settings.thumbnail_px, settings.max_pixels)
            except ImageError as exc:
                status = 404 if exc.status == 404 else 422
                raise HTTPException(status, f"the file of image {image_id} cannot be shown: {exc}") from None

        data = await state.compute(make, "thumbnail")
        state.thumbnails.put(key, data)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


@router.delete("/images/{image_id}", dependencies=[WriterDep], responses=errors(401, 404, 422))
def remove_image(state: StateDep, image_id: ImageId) -> dict:
    with state.lock.write():
        if not state.index.remove(image_id):
            raise HTTPException(404, f"no image with id {image_id}")
    state.compactor.maybe()
    return {"id": image_id, "removed": True}


@router.get("/positions", responses=errors(422))
def positions(state: StateDep, limit: Annotated[int, Query(ge=1, le=1_000_000)] = 5000) -> dict:
    """Database positions for the page's map: [[id, lat, lon], ...] (evenly subsampled to limit)."""
    return {"positions": state.index.map_points(limit)}
