"""vpr.sfm_db: the photos of one camera share one COLMAP camera, its EXIF focal length the prior; a photo
without EXIF, or of another camera or setting, has its own."""

from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from vpr.sfm_db import camera_groups, camera_key, photo_size, write_database


def _photo(path, size=(320, 240), make="Apple", model="iPhone 4S", focal=4.3, f35=35, orientation=None):
    exif = Image.Exif()
    if make:
        exif[271], exif[272] = make, model
    if orientation:
        exif[274] = orientation
    if focal:
        ifd = exif.get_ifd(0x8769)
        ifd[37386], ifd[41989] = focal, f35
    Image.new("RGB", size, (90, 120, 150)).save(path, exif=exif)
    return path


def test_the_key_is_the_body_the_focal_length_and_the_upright_size(tmp_path):
    a = _photo(tmp_path / "a.jpg")
    assert camera_key(a, photo_size(a)) == ("Apple", "iPhone 4S", 4.3, 35.0, 320, 240)
    turned = _photo(tmp_path / "t.jpg", orientation=6)  # stored 320x240, shown 240x320
    assert photo_size(turned) == (240, 320) and camera_key(turned, photo_size(turned))[-2:] == (240, 320)
    # a phone that writes no body (Lund's) is still known by its focal length and size
    assert camera_key(_photo(tmp_path / "n.jpg", make=None), (320, 240)) == ("", "", 4.3, 35.0, 320, 240)
    assert camera_key(_photo(tmp_path / "f.jpg", focal=None), (320, 240)) is None  # no focal: its own
    Image.new("RGB", (320, 240)).save(tmp_path / "bare.png")
    assert camera_key(tmp_path / "bare.png", (320, 240)) is None
    (tmp_path / "junk.jpg").write_bytes(b"not a photo")
    assert camera_key(tmp_path / "junk.jpg", (320, 240)) is None


def test_photos_group_by_key_and_a_photo_without_one_stands_alone():
    k1, k2 = ("A", "x", 4.3, 35.0, 320, 240), ("A", "x", 6.0, 50.0, 320, 240)
    assert camera_groups([k1, None, k1, k2, None, k2, k1]) == [[0, 2, 6], [1], [3, 5], [4]]
    assert camera_groups([]) == []


def test_the_database_has_one_camera_per_group_with_the_exif_focal_prior(tmp_path):
    pycolmap = pytest.importorskip("pycolmap", reason="vpr sfm writes COLMAP's database with pycolmap")
    root = tmp_path / "photos"
    root.mkdir()
    paths = [
        _photo(root / "0.jpg"),
        _photo(root / "1.jpg"),
        _photo(root / "2.jpg", focal=6.0, f35=50),  # the same phone zoomed: another camera
        _photo(root / "3.jpg", make=None, focal=None),  # nothing known: its own
        _photo(root / "4.jpg"),
    ]
    names = [p.name for p in paths]
    feats = [SimpleNamespace(kpts=np.array([[10.0 + i, 20.0], [30.0, 40.0]])) for i in range(len(paths))]
    db_path = tmp_path / "database.db"
    kept, exif = write_database(
        pycolmap, db_path, root, names, paths, feats, [(0, 1)], [np.array([[0, 0]])], 320, 1
    )
    assert kept == 1 and np.allclose(exif[[0, 1, 4]], 35 / 36 * 320) and np.isnan(exif[3])
    assert exif[2] == pytest.approx(50 / 36 * 320)
    db = pycolmap.Database.open(str(db_path))
    try:
        camera = {im.name: im.camera_id for im in db.read_all_images()}
        assert camera["0.jpg"] == camera["1.jpg"] == camera["4.jpg"]
        assert len({camera["0.jpg"], camera["2.jpg"], camera["3.jpg"]}) == 3 and db.num_cameras() == 3
        shared = db.read_camera(camera["0.jpg"])
        assert shared.has_prior_focal_length and shared.params[0] == pytest.approx(35 / 36 * 320)
        assert not db.read_camera(camera["3.jpg"]).has_prior_focal_length
        assert db.read_keypoints(db.read_image_with_name("1.jpg").image_id).shape[0] == 2
    finally:
        db.close()
