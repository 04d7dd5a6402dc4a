"""Response models of the API."""

from __future__ import annotations

from pydantic import BaseModel


class MatchOut(BaseModel):
    id: int
    name: str
    lat: float | None
    lon: float | None
    score: float
    inliers: int | None
    distance_m: float | None = None


class EstimateOut(BaseModel):
    lat: float
    lon: float
    uncertainty_m: float
    confidence: float
    support: int


class QueryOut(BaseModel):
    matches: list[MatchOut]
    estimate: EstimateOut | None
    abstain_reason: str | None
    index_version: str
    num_keypoints: int
    timings_ms: dict[str, float]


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
