"""Image decoding with limits (format from the bytes, pixel cap before a full decode) and resizing."""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from .errors import ImageError, VprError

DEFAULT_MAX_PIXELS = 50_000_000
# every step of the pipeline works on at most 640 px (local features, XFeat) or 320 px (the CNN): a larger
# photo is downscaled once, at decode, so no step ever touches 50 Mpx (JPEGs are decoded reduced)
WORK_MAX_SIDE = 2048
# magic bytes -> format name
SIGNATURES = {
    b"\xff\xd8\xff": "jpeg",
    b"\x89PNG\r\n\x1a\n": "png",
    b"II*\x00": "tiff",
    b"MM\x00*": "tiff",
    b"BM": "bmp",
}
HEIF_BRANDS = (b"heic", b"heix", b"hevc", b"hevx", b"heim", b"heis", b"mif1", b"msf1")
# the one set of formats vpr reads, from a folder as over HTTP (the service's default too)
ALLOWED_FORMATS = ("jpeg", "png", "webp", "tiff", "bmp", "heif")

try:  # HEIC/HEIF (phones' photos) through PIL; OpenCV cannot decode them
    import pillow_heif

    pillow_heif.register_heif_opener()
except ImportError:  # pragma: no cover - a dependency; without it HEIC is refused in one line
    pillow_heif = None


def sniff_format(data: bytes) -> str | None:
    """The image format told by the leading bytes (jpeg, png, webp, tiff, bmp, heif), or None."""
    for magic, name in SIGNATURES.items():
        if data.startswith(magic):
            return name
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[4:8] == b"ftyp" and data[8:12] in HEIF_BRANDS:
        return "heif"
    return None


# PIL only ever reads headers and EXIF in vpr (OpenCV decodes, after our own pixel cap): its
# decompression-bomb check, which warns in two lines of its own or raises before our one-line limit
# message, is off for the process (set once: swapping it per call would race between threads)
Image.MAX_IMAGE_PIXELS = None


def open_header(source) -> Image.Image:
    """A PIL image opened for its header and EXIF only (a path or a file object; a context manager)."""
    return Image.open(source)


# what decoding does, bounded beside what the header claims: a progressive JPEG is decoded once per scan
# (ordinary encoders write up to ~12; 12,000 scans of end-of-band runs kept cv2.imdecode busy for 114 s),
# and a TIFF tile is decoded whole whatever the image's size (a 100 x 100 TIFF holding a 16384 x 16000
# tile took 3.7 s and 1 GB)
MAX_JPEG_SCANS = 100
TILE_SLACK = 16  # TIFF tiles are multiples of 16 px and may overhang the image by less than a tile


def image_size(data: bytes, source: str = "image") -> tuple[int, int]:
    """(width, height) read from the header only, so a decompression bomb is never decoded; a header
    whose decoding would cost far more than its size says (check_decode_cost) is refused too."""
    try:
        with open_header(io.BytesIO(data)) as im:
            check_decode_cost(im, data, source)
            return im.size
    except UnidentifiedImageError:
        raise ImageError(f"{source}: not a readable image (unknown or unsupported format)") from None
    except (OSError, ValueError) as exc:
        raise ImageError(f"{source}: not a readable image ({exc})") from None


def check_decode_cost(im: Image.Image, data: bytes, source: str) -> None:
    """ImageError (413) when decoding im would do far more work than its pixel count: more JPEG scans
    than MAX_JPEG_SCANS (every SOS marker, the EXIF thumbnail's included: entropy-coded data never holds
    one), or a TIFF tile or strip larger than the image it belongs to (padded to whole 16-px tiles)."""
    if im.format == "JPEG":
        scans = data.count(b"\xff\xda")
        if scans > MAX_JPEG_SCANS:
            raise ImageError(
                f"{source}: a JPEG of {scans} scans (the limit is {MAX_JPEG_SCANS}; encoders write ~10)", 413
            )
    elif im.format == "TIFF":
        w, h = im.size
        tags = getattr(im, "tag_v2", {})
        tile_w, tile_h = int(tags.get(322, 0) or 0), int(tags.get(323, 0) or 0)  # TileWidth, TileLength
        pad = lambda n: -(-max(n, 1) // TILE_SLACK) * TILE_SLACK
        if (tile_w or tile_h) and (tile_w > pad(w) or tile_h > pad(h)):
            raise ImageError(
                f"{source}: a TIFF of {w}x{h} pixels with {tile_w}x{tile_h} tiles (a tile larger than its "
                "image is refused)",
                413,
            )


PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # by colour type: grey, RGB, palette, grey + alpha, RGBA


ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def png_data_bytes(width: int, height: int, depth: int, colour_type: int, interlaced: bool) -> int:
    """The bytes a PNG's image data inflates to (PNG spec 7.2, 8.2): each row's filter byte and its
    packed pixels, of the whole image or of each of Adam7's seven passes."""
    bits = PNG_CHANNELS.get(colour_type, 4) * depth
    passes = ADAM7 if interlaced else ((0, 0, 1, 1),)
    total = 0
    for x0, y0, dx, dy in passes:
        w, h = -(-(width - x0) // dx), -(-(height - y0) // dy)
        if w > 0 and h > 0:
            total += h * (1 + -(-w * bits // 8))
    return total


def check_png_inflation(data: bytes, source: str, piece: int = 1 << 20) -> None:
    """ImageError (413) when a PNG's IDAT stream inflates to more than its header's image can hold:
    decoders inflate it all, so a 1 MB file declared 64 x 64 whose IDAT inflates to 1 GB took 2.8 s (a
    19.8 MB one, 75 s). The stream is inflated here piece by piece, nothing kept, and stopped as soon as
    it passes what the image needs, so the work is bounded by the header's pixels (the pixel cap)."""
    pos, limit, out = 8, None, 0
    inflate = zlib.decompressobj()
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR" and len(body) >= 13:
            w, h, depth, colour_type, _, _, interlace = struct.unpack(">IIBBBBB", body[:13])
            limit = png_data_bytes(w, h, depth, colour_type, interlace == 1)
        elif kind == b"IDAT" and limit is not None and not inflate.eof:
            try:
                while body and not inflate.eof:
                    out += len(inflate.decompress(body, piece))
                    body = inflate.unconsumed_tail
                    if out > limit:
                        raise ImageError(
                            f"{source}: a PNG of {w}x{h} pixels whose image data inflates past the "
                            f"{limit} bytes they need (a decompression bomb)",
                            413,
                        )
            except zlib.error:
                return  # corrupt data: the decoder says so
        elif kind == b"IEND":
            return


def decode_image(
    data: bytes,
    source: str = "image",
    max_pixels: int = DEFAULT_MAX_PIXELS,
    allowed: tuple[str, ...] | None = None,
    colour: bool = True,
) -> np.ndarray:
    """Decode bytes to a BGR uint8 [H, W, 3] image (grayscale [H, W] with colour False), refusing unknown
    formats and oversized images."""
    if not data:
        raise ImageError(f"{source}: empty file")
    fmt = sniff_format(data)
    if allowed is not None and fmt not in allowed:
        raise ImageError(f"{source}: unsupported image format (accepted: {', '.join(allowed)})", 415)
    w, h = image_size(data, source)
    if w * h > max_pixels:
        raise ImageError(f"{source}: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}", 413)
    if fmt == "png":  # after the pixel cap: the check inflates up to what those pixels need
        check_png_inflation(data, source)
    if fmt == "heif":
        img = _decode_heif(data, source, colour)
    else:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), _decode_flag(fmt, max(w, h), colour))
    if img is None or img.size == 0:
        raise ImageError(f"{source}: image data is truncated or corrupt")
    img, _ = resize_max_side(img, WORK_MAX_SIDE)
    return img


def _decode_heif(data: bytes, source: str, colour: bool) -> np.ndarray | None:
    if pillow_heif is None:
        raise ImageError(f"{source}: a HEIC/HEIF image needs pillow-heif (pip install pillow-heif)", 415)
    try:
        with Image.open(io.BytesIO(data)) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (OSError, ValueError):
        return None
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR if colour else cv2.COLOR_RGB2GRAY)


def _decode_flag(fmt: str | None, side: int, colour: bool) -> int:
    """OpenCV's decode flag: a JPEG much larger than WORK_MAX_SIDE is decoded at 1/2, 1/4 or 1/8 (DCT
    scaling), still at least WORK_MAX_SIDE on its longer side."""
    reduce = 1
    while fmt == "jpeg" and side // (reduce * 2) >= WORK_MAX_SIDE and reduce < 8:
        reduce *= 2
    flags = {
        (True, 1): cv2.IMREAD_COLOR,
        (False, 1): cv2.IMREAD_GRAYSCALE,
        (True, 2): cv2.IMREAD_REDUCED_COLOR_2,
        (False, 2): cv2.IMREAD_REDUCED_GRAYSCALE_2,
        (True, 4): cv2.IMREAD_REDUCED_COLOR_4,
        (False, 4): cv2.IMREAD_REDUCED_GRAYSCALE_4,
        (True, 8): cv2.IMREAD_REDUCED_COLOR_8,
        (False, 8): cv2.IMREAD_REDUCED_GRAYSCALE_8,
    }
    return flags[(colour, reduce)]


def decode_gray(
    data: bytes,
    source: str = "image",
    max_pixels: int = DEFAULT_MAX_PIXELS,
    allowed: tuple[str, ...] | None = None,
) -> np.ndarray:
    """Decode bytes to a grayscale uint8 [H, W] image (see decode_image)."""
    return decode_image(data, source, max_pixels, allowed, colour=False)


def read_image(path: str | Path, max_pixels: int = DEFAULT_MAX_PIXELS, colour: bool = True) -> np.ndarray:
    """Read an image file as BGR uint8 [H, W, 3] (or grayscale [H, W]); a missing or broken file raises
    ImageError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ImageError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return decode_image(data, str(path), max_pixels, colour=colour)


def read_gray(path: str | Path, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Read an image file as grayscale uint8 [H, W]."""
    return read_image(path, max_pixels, colour=False)


def as_gray(img: np.ndarray) -> np.ndarray:
    """The grayscale [H, W] version of a BGR or grayscale image (local features see grey)."""
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def open_reduced(path: str | Path, max_side: int, max_pixels: int = DEFAULT_MAX_PIXELS) -> Image.Image:
    """An image file decoded at reduced size where its format allows it (JPEG's DCT scaling: a 7000 x 7000
    photo is decoded at 875 x 875 for a 200-px thumbnail, not at 147 MB), refused above max_pixels from
    its header. Caller closes it."""
    try:
        im = Image.open(path)
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file", 404) from None
    except (UnidentifiedImageError, OSError) as exc:
        raise ImageError(f"{path}: not a readable image ({exc})") from None
    w, h = im.size
    if w * h > max_pixels:
        im.close()
        raise ImageError(f"{path}: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}", 413)
    im.draft("RGB", (max_side, max_side))
    try:
        im.load()
    except (OSError, ValueError) as exc:
        im.close()
        raise ImageError(f"{path}: image data is truncated or corrupt ({exc})") from None
    return im


def thumbnail_jpeg(path: str | Path, max_side: int, max_pixels: int = DEFAULT_MAX_PIXELS) -> bytes:
    """A JPEG of at most max_side pixels on its longer side, from a reduced decode (open_reduced)."""
    with open_reduced(path, max_side, max_pixels) as im:
        small = im.convert("RGB")
        small.thumbnail((max_side, max_side))
        buf = io.BytesIO()
        small.save(buf, "JPEG", quality=85)
    return buf.getvalue()


def resize_max_side(img: np.ndarray, max_side: int | None) -> tuple[np.ndarray, float]:
    """Downscale so the longest side is at most max_side; returns the image and the scale applied."""
    h, w = img.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return img, 1.0
    scale = max_side / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA), scale


VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")


def is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def video_frames(path: Path, stride: int = 1) -> Iterator[tuple[str, np.ndarray]]:
    """(name `video#frame`, BGR frame) of every stride-th frame of a video, decoded by OpenCV."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VprError(f"{path}: OpenCV cannot open this video (unknown container or codec)")
    i = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if i % stride == 0:
                yield f"{path.name}#{i}", frame
            i += 1
    finally:
        cap.release()
    if i == 0:
        raise VprError(f"{path}: no frame of the video could be decoded")
