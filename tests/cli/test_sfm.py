"""vpr.cli.sfm (and vpr.sfm): `vpr sfm` registers real tourist photos, and its bad inputs."""

import pytest

from tests.helpers import shared
from vpr.cli import main as cli

pytest.importorskip("pycolmap", reason="vpr sfm runs COLMAP's mapper through pycolmap (the sfm extra)")


def test_sfm_registers_sacre_coeur_then_poses_its_photos(tmp_path, capsys):
    """The 10 photos, one of them stored rotated with an EXIF orientation (as phones write them): all are
    registered, that one upright as vpr sees it; then indexed with the model and localized."""
    import shutil

    from PIL import Image

    photos = tmp_path / "photos"
    shutil.copytree(shared("sacre_coeur"), photos)
    turned = min(photos.glob("*.jpg"))
    with Image.open(turned) as im:
        upright = im.size
        exif = Image.Exif()
        exif[274] = 6  # the stored pixels are turned 90 degrees anticlockwise: shown turned clockwise
        im.transpose(Image.Transpose.ROTATE_90).save(turned, quality=95, exif=exif)
    model = tmp_path / "model"
    assert cli(["sfm", str(photos), "--out", str(model)]) == 0
    out = capsys.readouterr().out
    assert "10 of 10 photos registered" in out, out
    from vpr.colmap import read_model

    assert tuple(read_model(model).images[turned.name].camera[3:].astype(int)) == upright
    assert (model / "images.bin").is_file() and (model / "vpr.json").is_file()
    import json

    about = json.loads((model / "vpr.json").read_text())
    assert about["geo"] is None and about["health"]["ok"], about  # no GPS: its own frame, checked
    assert "checked against the photos: no disagreement found" in out
    # as if geo-registered (`vpr sfm` of geotagged photos): poses come back in metres and lat/lon
    about["geo"] = {"frame": "enu", "zone": "31U", "origin": [452000.0, 5412000.0]}
    (model / "vpr.json").write_text(json.dumps(about))
    # the model's keypoints are the index's: the preset is taken from the model
    assert cli(["index", str(photos), "--out", str(tmp_path / "idx"), "--sfm", str(model)]) == 0
    one = min(photos.glob("*.jpg"))
    assert cli(["query", str(tmp_path / "idx"), str(one), "--pose", "--top-k", "3"]) == 0
    text = capsys.readouterr().out
    assert "pose: centre" in text and "(estimated)" in text
    line = next(x for x in text.splitlines() if x.startswith("pose position: "))
    lat, lon = (float(v) for v in line.removeprefix("pose position: ").split(" (")[0].split(", "))
    assert 48.8 < lat < 48.9 and 2.3 < lon < 2.4 and "m east" in line, line


def test_sfm_bad_inputs(tmp_path, capsys):
    (tmp_path / "one").mkdir()
    from PIL import Image

    Image.new("RGB", (64, 48)).save(tmp_path / "one" / "a.jpg")
    assert cli(["sfm", str(tmp_path / "one"), "--out", str(tmp_path / "m")]) == 2
    assert "needs at least 2 photos, found 1" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert cli(["sfm", str(tmp_path / "one"), "--out", str(tmp_path / "full")]) == 2
    err = capsys.readouterr().err
    assert "needs at least 2 photos" in err or "is not empty" in err
    with pytest.raises(SystemExit):
        cli(["sfm", str(tmp_path / "one"), "--out", str(tmp_path / "m"), "--mapper", "magic"])
    assert "invalid choice: 'magic'" in capsys.readouterr().err
    from vpr.errors import ConfigError
    from vpr.sfm import main as sfm

    with pytest.raises(ConfigError, match=r"mapper must be one of \{auto,global,incremental\}, not 'magic'"):
        sfm(tmp_path / "one", tmp_path / "m", mapper="magic")


def test_a_failed_sfm_run_leaves_the_output_folder_as_it_found_it(tmp_path, capfd):
    """Photos that share nothing: COLMAP registers no model, the error says so, and neither database.db,
        models/, pairs.txt nor work/ is left behind (the folder is gone, or empty as it was); COLMAP's own "Failed
    to create any sparse model" stays off stderr (capfd: glog writes there from C++), vpr's line says it."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(0)
    (tmp_path / "noise").mkdir()
    for i in range(3):
        Image.fromarray(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)).save(
            tmp_path / "noise" / f"{i}.jpg"
        )
    out = tmp_path / "model"
    assert cli(["sfm", str(tmp_path / "noise"), "--out", str(out)]) != 0
    err = capfd.readouterr().err
    assert "registered no model" in err and "Failed to create" not in err, err
    assert not out.exists()
    out.mkdir()  # an empty folder given: left empty
    assert cli(["sfm", str(tmp_path / "noise"), "--out", str(out)]) != 0
    assert out.is_dir() and not any(out.iterdir())


def test_a_manifest_of_photos_elsewhere_needs_and_takes_an_image_root(tmp_path, capsys):
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(1)
    photos = tmp_path / "photos" / "walk"
    photos.mkdir(parents=True)
    for i in range(3):
        Image.fromarray(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)).save(photos / f"{i}.jpg")
    manifest = tmp_path / "lists" / "walk.csv"
    manifest.parent.mkdir()
    manifest.write_text(
        "path,lat,lon\n" + "".join(f"{photos / f'{i}.jpg'},55.70{i},13.19\n" for i in range(3))
    )
    assert cli(["sfm", str(manifest), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert "the photos are not all under" in err and "--image-root" in err
    # with the folder that holds them, the run goes on to COLMAP (which finds no model in noise)
    assert (
        cli(["sfm", str(manifest), "--out", str(tmp_path / "m"), "--image-root", str(tmp_path / "photos")])
        != 0
    )
    assert "registered no model" in capsys.readouterr().err
    assert (
        cli(["sfm", str(manifest), "--out", str(tmp_path / "m"), "--image-root", str(tmp_path / "nope")]) == 2
    )
    assert f"--image-root {tmp_path / 'nope'}: not a folder" in capsys.readouterr().err


def test_sfm_maps_a_street_walk_onto_its_gps_with_one_camera(tmp_path, capsys):
    """Lund's 15 alternate frames (a forward walk down one street, one phone, EXIF GPS in each): every
    photo is registered, in one shared camera, and the model follows the walk's GPS after alignment
    (before the global mapper and the shared camera COLMAP registered no model from them)."""
    import json

    import numpy as np

    lund = shared("lund")
    photos = tmp_path / "walk"
    photos.mkdir()
    for p in sorted(lund.glob("*.jpg"))[::2]:
        (photos / p.name).symlink_to(p.resolve())
    model = tmp_path / "model"
    assert cli(["sfm", str(photos), "--out", str(model)]) == 0
    out = capsys.readouterr().out
    assert "15 of 15 photos registered" in out and "checked against the photos: no disagreement" in out, out
    about = json.loads((model / "vpr.json").read_text())
    assert about["mapper"] == "global" and about["geo"]["frame"] == "enu" and about["geo"]["zone"] == "33U"
    error = about["health"]["gps_error_m"]
    assert error["median"] < 6.0 and error["max"] < 30.0, error
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_cameras() == 1  # one phone, one camera
    # an index on the model poses a photo of that phone with the focal length the model refined for it
    assert cli(["index", str(photos), "--out", str(tmp_path / "idx"), "--sfm", str(model)]) == 0
    assert cli(["query", str(tmp_path / "idx"), str(photos / "15.jpg"), "--pose", "--top-k", "3"]) == 0
    text = capsys.readouterr().out
    assert " px (model)" in text, text
    line = next(x for x in text.splitlines() if x.startswith("pose position: "))
    east, north = (float(line.split("(")[1].split(" m ")[k].split(", ")[-1]) for k in (0, 1))
    centre = next(im for im in rec.images.values() if im.name == "15.jpg").projection_center()
    assert np.hypot(east - centre[0], north - centre[1]) < 0.5, (line, centre)
