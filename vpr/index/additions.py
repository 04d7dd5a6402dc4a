"""An image to add to a live index (the service's POST /v1/images, `vpr images add`): decoded under the
limits, placed at a given position or its EXIF GPS, described with the index's models; the metadata row
that `Index.add` logs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..datasets.exif import GpsTagError, gps_from_bytes
from ..errors import ImageError
from ..images import DEFAULT_MAX_PIXELS, decode_image, sniff_format
from .describe import describe
from .record import ImageFeatures

STORED_EXTENSIONS = {
    "jpeg": "jpg",
    "png": "png",
    "webp": "webp",
    "tiff": "tif",
    "bmp": "bmp",
    "heif": "heic",
}  # of the bytes an addition keeps


@dataclass(frozen=True)
class Addition:
    """What Index.add stores of a new image: its row, its features (XFeat's too, when the index has
    them) and the extension its bytes are kept under."""

    row: dict
    features: ImageFeatures
    ext: str


def prepare(
    index,
    data: bytes,
    source: str,
    name: str,
    latlon: tuple[float, float] | None = None,
    heading: float | None = None,
    key: str | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    allowed: tuple[str, ...] | None = None,
    hint: str = "give its position",
) -> Addition:
    """The addition of an image's bytes to index: at latlon or its EXIF GPS (an index that holds no
    positions, retrieval only, grows without them); ImageError 422 when it has no position though the
    index has, or could never be matched (no local features)."""
    img = decode_image(data, source, max_pixels, allowed)
    if latlon is None:
        try:
            latlon = gps_from_bytes(data)
        except GpsTagError as exc:
            raise ImageError(f"{source}: {exc}; {hint}", 422) from None
        if latlon is not None and not (-90 <= latlon[0] <= 90 and -180 <= latlon[1] <= 180):
            raise ImageError(
                f"{source}: the image's EXIF GPS position ({latlon[0]:g}, {latlon[1]:g}) is out of range "
                f"(latitude in [-90, 90], longitude in [-180, 180]); {hint}",
                422,
            )
    if latlon is None and index.has_positions:
        raise ImageError(f"{source}: the image has no EXIF GPS position; {hint}", 422)
    qf, _ = describe(index, img)
    if len(qf.kpts) == 0:
        raise ImageError(f"{source}: the image has no local features, so it could never be matched", 422)
    xfeat = index.xfeat.extractor()(img) if index.xfeat is not None else None
    features = ImageFeatures(qf.kpts, qf.desc, qf.descriptors, xfeat, qf.words, qf.vlad)
    ext = STORED_EXTENSIONS.get(sniff_format(data) or "") or Path(source).suffix.lstrip(".").lower() or "img"
    lat, lon = latlon if latlon is not None else (None, None)
    return Addition(addition_row(name, lat, lon, heading, key), features, ext)


def addition_row(
    name: str, lat: float | None, lon: float | None, heading: float | None = None, key: str | None = None
) -> dict:
    """The metadata row of an image added to a live index (lat/lon None: without a position); the id and
    the path of the stored bytes are set by Index.add."""
    from .. import geo

    east, north, zone = geo.latlon_to_utm(lat, lon) if lat is not None else (None, None, None)
    row = {"name": name[:255], "lat": lat, "lon": lon, "easting": east, "northing": north, "zone": zone}
    row |= {"heading": heading, "timestamp": None, "place": None, "path": ""}
    return row | ({"idempotency_key": key} if key is not None else {})
