"""Service settings, from the environment (prefix VPR_) or `vpr serve` options: the one place their
defaults are written (`vpr serve --help` and the Dockerfile read them from here)."""

from pydantic import field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from vpr.images import ALLOWED_FORMATS, DEFAULT_MAX_PIXELS


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VPR_")

    index: str = "index"
    max_upload_bytes: int = 20 * 1024 * 1024  # refused with 413 while streaming
    max_pixels: int = DEFAULT_MAX_PIXELS  # decoded-pixel cap, checked from the header before decoding
    # decoded pixels of all the images of one request (a sequence's frames), from their headers: one
    # anonymous request cannot hold a compute slot for minutes (a 50-Mpx PNG takes ~1.3 s to decode)
    max_request_pixels: int = 4 * DEFAULT_MAX_PIXELS
    max_concurrency: int = 2  # queries computed at once (one per core is the sweet spot)
    max_queue: int = 64  # queries waiting for a slot; beyond this they are answered 503 at once
    request_timeout_s: float = 30.0  # per-request budget; over it the answer is 504
    body_timeout_s: float = 30.0  # the whole request body must arrive within this; else 408
    # after its first 5 s a body must average this many bytes a second (else 408): a trickling client
    # is cut off in seconds, not after the whole body timeout
    min_body_bytes_per_s: float = 4096.0
    # bytes of the uploads being received at once, all requests together (beyond: 503); a slow client
    # holds the bytes it sent, never a compute slot
    max_receiving_bytes: int = 512 * 1024 * 1024
    header_timeout_s: float = 10.0  # a connection that sends no complete request headers is closed
    verify_budget_ms: float = 5000.0  # RANSAC time budget of one query
    max_sequence_frames: int = 100  # frames of one POST /v1/query/sequence (longer runs: sessions)
    max_sessions: int = 64  # open streaming sessions (each holds L x N floats); beyond: 429
    session_ttl_s: float = 300.0  # a session idle this long is closed
    allowed_formats: tuple[str, ...] = ALLOWED_FORMATS
    thumbnail_px: int = 200
    # map tiles under the page's map, from a tile server you run or may use, e.g.
    # https://tiles.example.org/{z}/{x}/{y}.png (never a built-in external host; without it the page
    # draws positions, scale bar and north arrow on a blank background and needs no network)
    tile_url: str | None = None
    # when set, additions and deletions need `Authorization: Bearer <token>` (queries stay open)
    api_token: str | None = None
    # live changes are folded into a new version in the background after this many additions and
    # removals (0: only on POST /v1/admin/compact), or once the log is this large (0: no size limit)
    compact_after_changes: int = 1000
    compact_after_log_bytes: int = 64 * 1024 * 1024

    @field_validator("api_token")
    @classmethod
    def _token(cls, v: str | None) -> str | None:
        # a Bearer token travels in a header, which carries printable ASCII: any other token could never
        # be sent, so every change would be refused with nothing saying why
        if v is not None and (not v or not all(33 <= ord(c) <= 126 for c in v)):
            raise ValueError("VPR_API_TOKEN must be printable ASCII without spaces (it is sent as a header)")
        return v

    @field_validator("tile_url")
    @classmethod
    def _tile_template(cls, v: str | None) -> str | None:
        if v is not None and (
            not v.startswith(("http://", "https://")) or not all(k in v for k in ("{z}", "{x}", "{y}"))
        ):
            raise ValueError("VPR_TILE_URL must be an http(s) URL template with {z}, {x} and {y}")
        return v
