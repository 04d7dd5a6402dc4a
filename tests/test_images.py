"""vpr.images: decoding errors and limits."""

import numpy as np
import pytest

from tests.helpers import png_file
from vpr.errors import ImageError


def test_image_errors(tmp_path):
    from vpr.images import decode_gray, read_gray

    with pytest.raises(ImageError, match="empty file"):
        decode_gray(b"")
    with pytest.raises(ImageError, match="cannot read"):
        read_gray(tmp_path / "missing.jpg")
    import cv2

    _ok, png = cv2.imencode(".png", np.zeros((100, 100), np.uint8))
    with pytest.raises(ImageError, match="exceeds the limit"):
        decode_gray(png.tobytes(), max_pixels=5000)
    with pytest.raises(ImageError, match="unsupported image format"):
        decode_gray(b"GIF89a" + bytes(100), allowed=("jpeg", "png"))
    with pytest.raises(ImageError, match="truncated or corrupt"):
        decode_gray(png.tobytes()[:60])


def test_a_huge_header_gets_our_one_line_limit_and_no_pil_warning(recwarn):
    import io

    from PIL import Image

    from vpr.images import decode_image

    buf = io.BytesIO()
    Image.new("1", (12000, 12000)).save(buf, "PNG")  # 144 Mpx, a small file
    with pytest.raises(ImageError, match=r"^big.png: 12000x12000 = 144000000 pixels exceeds the limit"):
        decode_image(buf.getvalue(), "big.png")
    assert not [w for w in recwarn if "DecompressionBomb" in type(w.message).__name__]


def test_a_large_photo_is_downscaled_once_at_decode(tmp_path):
    import cv2
    import numpy as np

    from vpr.images import WORK_MAX_SIDE, _decode_flag, decode_image

    rng = np.random.default_rng(0)
    big = cv2.resize(rng.integers(0, 255, (60, 100, 3), dtype=np.uint8), (5000, 3000))
    jpeg = cv2.imencode(".jpg", big)[1].tobytes()
    png = cv2.imencode(".png", big[:, :2500])[1].tobytes()
    assert _decode_flag("jpeg", 5000, True) == cv2.IMREAD_REDUCED_COLOR_2  # 2500 px, still >= 2048
    assert _decode_flag("jpeg", 20000, False) == cv2.IMREAD_REDUCED_GRAYSCALE_8
    assert _decode_flag("png", 5000, True) == cv2.IMREAD_COLOR  # PNG has no reduced decode
    assert decode_image(jpeg).shape == (1229, WORK_MAX_SIDE, 3)
    assert decode_image(png).shape == (WORK_MAX_SIDE, 1707, 3)
    small = cv2.imencode(".png", big[:600, :800])[1].tobytes()
    assert decode_image(small).shape == (600, 800, 3)  # what the pipeline needs is never touched


def test_heic_tiff_and_bmp_decode_and_other_photo_formats_are_named_not_dropped(tmp_path, vpr_log):
    import pillow_heif
    from PIL import Image

    from vpr.datasets import load_dataset
    from vpr.images import ALLOWED_FORMATS, read_image, sniff_format

    pillow_heif.register_heif_opener()
    y, x = np.mgrid[:48, :64]
    rgb = np.stack([x * 4, y * 5, np.full_like(x, 90)], -1).astype(np.uint8)  # smooth: lossy HEIC keeps it
    for ext, fmt in (("heic", "heif"), ("tif", "tiff"), ("bmp", "bmp")):
        path = tmp_path / f"p.{ext}"
        Image.fromarray(rgb).save(path)
        assert sniff_format(path.read_bytes()) == fmt and fmt in ALLOWED_FORMATS
        img = read_image(path)
        assert img.shape == (48, 64, 3) and np.abs(img[..., ::-1].astype(int) - rgb).mean() < 12  # BGR
    (tmp_path / "anim.gif").write_bytes(b"GIF89a" + bytes(32))
    (tmp_path / "raw.dng").write_bytes(bytes(32))
    ds = load_dataset(tmp_path)
    assert len(ds.database) == 3
    assert "skipped 1 .dng, 1 .gif (formats vpr does not read" in vpr_log.text


def _adam7(img: np.ndarray) -> bytes:
    """An RGB image's rows in Adam7 order (PNG spec 8.2), filter 0: an independent interlaced encoder."""
    out = b""
    for x0, y0, dx, dy in (
        (0, 0, 8, 8),
        (4, 0, 8, 8),
        (0, 4, 4, 8),
        (2, 0, 4, 4),
        (0, 2, 2, 4),
        (1, 0, 2, 2),
        (0, 1, 1, 2),
    ):
        sub = img[y0::dy, x0::dx]
        if sub.size:
            out += b"".join(b"\0" + row.tobytes() for row in sub)
    return out


def test_a_png_whose_data_inflates_past_its_image_is_refused_before_decoding():
    """Issue 54 item 5: a PNG declared 64 x 64 whose IDAT inflates to 1 GB kept a decoder busy for
    seconds (19 GB: 75 s); the inflation is checked against the header's image, piece by piece."""
    import time

    from vpr.images import decode_image

    bomb = png_file(64, 64, b"\0" * 400_000_000)
    t0 = time.perf_counter()
    with pytest.raises(
        ImageError, match=r"a PNG of 64x64 pixels whose image data inflates past the 12352 bytes"
    ) as err:
        decode_image(bomb, "bomb.png")
    assert err.value.status == 413 and time.perf_counter() - t0 < 1.0
    exact = png_file(64, 64, b"\0" * (64 * (1 + 64 * 3)))  # exactly what the image needs: decoded
    assert decode_image(exact, "exact.png").shape == (64, 64, 3)
    with pytest.raises(ImageError, match="truncated or corrupt"):  # too little data: the decoder's call
        decode_image(png_file(64, 64, b"\0" * 100), "short.png")


@pytest.mark.parametrize("mode", ["RGB", "RGBA", "L", "LA", "P", "1", "I;16"])
def test_png_data_bytes_is_what_real_pngs_inflate_to(mode):
    """Against an independent reference: the inflated IDAT of PNGs that PIL writes (every colour type and
    depth it writes), and the Adam7 passes of an interlaced one written by hand, which OpenCV decodes."""
    import io
    import struct
    import zlib

    from PIL import Image

    from vpr.images import decode_image, png_data_bytes

    rng = np.random.default_rng(0)
    im = Image.fromarray(rng.integers(0, 255, (37, 53, 3), np.uint8)).convert(mode)
    buf = io.BytesIO()
    im.save(buf, "PNG")
    data, pos, idat, header = buf.getvalue(), 8, b"", None
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + length]
        header = struct.unpack(">IIBBBBB", body[:13]) if kind == b"IHDR" else header
        idat += body if kind == b"IDAT" else b""
        pos += 12 + length
    w, h, depth, colour_type, _, _, interlace = header
    assert len(zlib.decompress(idat)) == png_data_bytes(w, h, depth, colour_type, interlace == 1)
    assert decode_image(data, "real.png").shape[:2] == (37, 53)
    img = rng.integers(0, 255, (37, 53, 3), np.uint8)
    raw = _adam7(img)
    assert len(raw) == png_data_bytes(53, 37, 8, 2, True)
    decoded = decode_image(png_file(53, 37, raw, interlace=1), "interlaced.png")
    assert np.array_equal(decoded, img[:, :, ::-1])  # OpenCV's BGR of the same pixels
