"""vpr.images: decoding errors and limits."""

import numpy as np
import pytest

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
