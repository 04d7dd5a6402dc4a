"""Response models of the API."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel


class ErrorOut(BaseModel):
    """Every error answer: a one-line message, or FastAPI's list of invalid fields for a 422."""

    detail: str | list[dict[str, Any]]


ERROR_TEXT = {
    400: "bad input (an empty, truncated or unreadable image, a missing field)",
    401: "a change without the configured token",
    404: "no such image or session",
    408: "the request body arrived too slowly",
    413: "upload or image too large",
    415: "unsupported image format",
    422: "a parameter out of range or missing",
    429: "too many open sessions (see Retry-After)",
    503: "overloaded, still loading, or the search backend is unreachable (see Retry-After)",
    504: "over the time budget",
}


def errors(*codes: int) -> dict:
    """The `responses=` entry of a route that may answer these error statuses."""
    return {c: {"model": ErrorOut, "description": ERROR_TEXT[c]} for c in codes}


class MatchOut(BaseModel):
    id: int
    name: str
    lat: float | None
    lon: float | None
    score: float
    inliers: int | None
    xfeat_inliers: int | None = None  # XFeat inliers, for the near-ties the tie-break matched
    distance_m: float | None = None


class EstimateOut(BaseModel):
    lat: float
    lon: float
    uncertainty_m: float
    confidence: float
    support: int


class CameraOut(BaseModel):
    model: str
    width: int
    height: int
    params: list[float]  # fx, fy, cx, cy (COLMAP's PINHOLE, full-image pixels)
    source: str  # exif, prior, estimated (searched from the prior) or model (the scene model's, same camera)


class GeoPositionOut(BaseModel):
    """A geo-registered model's camera centre: metres east, north, up of the model's UTM origin, and where
    on Earth that is."""

    east_m: float
    north_m: float
    up_m: float
    lat: float
    lon: float


class PoseOut(BaseModel):
    qvec: list[float]  # world-to-camera rotation (w, x, y, z), COLMAP's convention
    tvec: list[float]
    centre: list[float]  # the camera centre in the model's frame
    inliers: int
    correspondences: int
    reprojection_px: float
    camera: CameraOut
    images: list[int] = []  # the database images whose 3D points support it
    position: GeoPositionOut | None = None  # the centre in metres and lat/lon (a geo-registered model)


class QueryOut(BaseModel):
    matches: list[MatchOut]
    estimate: EstimateOut | None
    abstain_reason: str | None
    index_version: str
    num_keypoints: int
    timings_ms: dict[str, float]
    pose: PoseOut | None = None  # asked for (the index has a model, or pose=true) and found
    pose_reason: str | None = None  # why a pose asked for is missing


class ImageOut(BaseModel):
    id: int
    name: str
    lat: float | None
    lon: float | None
    heading: float | None = None
    timestamp: str | None = None
    place: str | None = None
    added: bool = False


class AddedOut(BaseModel):
    id: int
    num_keypoints: int


class IndexOut(BaseModel):
    version: str
    images: int
    base_images: int
    added: int
    removed: int
    methods: list[str]
    backend: str  # where descriptors are searched, e.g. "faiss vlad IndexFlatIP" or "milvus URI collection"
    configuration: dict
    created: str
    tile_url: str | None = None  # the map tile server the page may load tiles from (VPR_TILE_URL)
    scene: dict | None = None  # {posed_images, model}: the index answers camera poses (`vpr index --sfm`)


class SequenceMatchOut(BaseModel):
    id: int
    name: str
    lat: float | None
    lon: float | None
    score: float  # sequence score: mean z-normalised similarity along the best velocity line


class PositionOut(BaseModel):
    lat: float
    lon: float


class FrameOut(BaseModel):
    frame: int  # frames matched in this sequence so far, this one included
    sequence_frames: int  # frames the score is computed over (at most sequence_length)
    sequence_length: int
    matches: list[SequenceMatchOut]
    position: PositionOut | None  # the best match's
    index_version: str
    timings_ms: dict[str, float]
    filename: str | None = None
    restarted: bool = False  # additions changed the database: the session's sequence started again


class SequenceOut(BaseModel):
    frames: list[FrameOut]
    index_version: str


class SessionOut(BaseModel):
    id: str
    sequence_length: int
    idle_expiry_s: float
    frames_url: str
