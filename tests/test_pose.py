"""vpr.pose (and vpr.colmap, vpr.index.scene): pose queries against a model-backed index of a synthetic city
rendered with known poses (`vpr synth --sfm`), and each bad case."""

import io
import json

import numpy as np
import pytest
from PIL import Image

from vpr import config
from vpr.cli import main as cli
from vpr.colmap import quaternion, read_model, rotation_error_deg, write_text_model
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth
from vpr.errors import ConfigError
from vpr.images import read_image
from vpr.index import build
from vpr.index.loaded import Index
from vpr.metrics import pose_recall
from vpr.pose import intrinsics
from vpr.retrieval import Retriever

pytest.importorskip("pycolmap", reason="pose tests read COLMAP models with pycolmap (the sfm extra)")


@pytest.fixture(scope="module")
def posed_city(tmp_path_factory):
    root = tmp_path_factory.mktemp("posed") / "city"
    synth(SynthConfig(places=6, seed=5), root, workers=1, models=True)
    index = root.parent / "index"
    build.main(
        config.resolve("default", {"xfeat": {"enabled": False}}),
        load_dataset(root),
        index,
        sfm=root / "sparse",
    )
    return root, index


def test_queries_of_a_city_with_known_poses_are_localized(posed_city):
    root, index_dir = posed_city
    truth = read_model(root / "sparse_queries")
    pos, rot = [], []
    with Index.load(index_dir) as index:
        assert index.scene is not None and index.scene.registered == 6
        assert index.manifest["scene"]["keypoints_with_3d"] > 0.9 * index.manifest["scene"]["keypoints"]
        r = Retriever(index)
        for im in load_dataset(root).queries:
            res = r.query(read_image(im.path), pose=True)
            gt = truth.images[f"queries/{im.path.name}"]
            assert res.pose is not None, res.pose_reason
            assert res.pose.camera.source == "estimated"  # no EXIF: the focal length searched from the prior
            pos.append(np.linalg.norm(res.pose.centre - gt.centre))
            rot.append(rotation_error_deg(res.pose.R, gt.R))
            assert res.pose.inliers >= 15 and "pose" in res.timings_ms
    m = pose_recall(pos, rot)
    assert m["localized"] == 6 and m["median_position"] < 0.25 and m["median_rotation_deg"] < 1.0, m
    assert m["0.5/5"] >= 5 / 6


def test_pose_bad_cases_say_why(posed_city, city_index, capsys):
    root, index_dir = posed_city
    with Index.load(index_dir) as index:
        blank = np.full((480, 640, 3), 128, np.uint8)  # no keypoints: nothing to put in correspondence
        res = Retriever(index).query(blank, pose=True)
        assert res.pose is None and res.pose_reason.startswith("too few 2D-3D correspondences: 0")
    with Index.load(city_index) as index:
        img = read_image(next(iter(load_dataset(root).queries)).path)
        res = Retriever(index).query(img, pose=True)
        assert res.pose is None and "built without --sfm" in res.pose_reason
    photo = str(next(iter(load_dataset(root).queries)).path)
    assert cli(["query", str(city_index), photo, "--pose"]) == 2
    assert "was built without --sfm" in capsys.readouterr().err
    # --sfm given what is not a model, and a model of other images
    assert cli(["index", str(root), "--out", str(root.parent / "bad"), "--sfm", str(root)]) == 2
    assert f"not a model, but it holds 2: pass {root / 'sparse'}" in capsys.readouterr().err
    assert cli(["index", str(root), "--out", str(root.parent / "bad"), "--sfm", str(root / "images")]) == 2
    assert "not a COLMAP model (no images.bin or images.txt)" in capsys.readouterr().err
    other = root.parent / "other"
    write_text_model(other, [(500, 320, 240, 640, 480)], [("elsewhere.jpg", 0, np.eye(3), np.zeros(3), [])])
    assert cli(["index", str(root), "--out", str(root.parent / "bad2"), "--sfm", str(other)]) == 2
    assert "none of the 6 database images is in the model" in capsys.readouterr().err


def test_cli_and_service_answer_the_pose(posed_city, index_copy, capsys):
    from fastapi.testclient import TestClient

    from service.config import Settings
    from service.main import create_app

    root, index_dir = posed_city
    photo = next(iter(load_dataset(root).queries)).path
    assert cli(["query", str(index_dir), str(photo), "--pose", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    pose = out["pose"]
    assert len(pose["qvec"]) == 4 and abs(np.linalg.norm(pose["qvec"]) - 1) < 1e-6
    assert pose["inliers"] >= 15 and pose["camera"]["source"] == "estimated" and pose["images"]
    with TestClient(create_app(Settings(index=str(index_dir)))) as client:
        r = client.post("/v1/query", files={"image": ("q.jpg", photo.read_bytes(), "image/jpeg")})
        assert (
            r.status_code == 200 and r.json()["pose"]["inliers"] >= 15
        )  # the index has a model: on by default
        assert r.json()["pose"]["centre"] == pytest.approx(pose["centre"], abs=1e-3)
        r = client.post(
            "/v1/query", files={"image": ("q.jpg", photo.read_bytes(), "image/jpeg")}, data={"pose": "false"}
        )
        assert r.status_code == 200 and r.json()["pose"] is None and r.json()["pose_reason"] is None
        assert client.get("/v1/index").json()["scene"]["posed_images"] == 6
    with TestClient(create_app(Settings(index=str(index_copy)))) as client:  # an index without a model
        r = client.post(
            "/v1/query", files={"image": ("q.jpg", photo.read_bytes(), "image/jpeg")}, data={"pose": "true"}
        )
        assert r.status_code == 200 and r.json()["pose"] is None
        assert "built without --sfm" in r.json()["pose_reason"] and r.json()["matches"]
        assert client.get("/v1/index").json()["scene"] is None
    import vpr

    with vpr.open(index_dir) as index:  # the Python API: the same pose
        res = index.query(photo, pose=True)
        assert res.pose.centre == pytest.approx(pose["centre"], abs=1e-3)
        assert index.to_dict(res)["pose"]["inliers"] == pose["inliers"]


def test_compaction_keeps_the_poses(posed_city, tmp_path):
    import shutil

    _, index_dir = posed_city
    copy = tmp_path / "index"
    shutil.copytree(index_dir, copy)
    with Index.load(copy) as index:
        before = index.scene.get(3)
        index.remove(int(index.ids_of([1])[0]))
    assert cli(["compact", str(copy)]) == 0
    with Index.load(copy) as index:
        assert index.scene.registered == 5 and len(index) == 5
        after = index.scene.get(2)  # the image at position 3 moved up by one
        np.testing.assert_array_equal(after.R, before.R)
        np.testing.assert_array_equal(after.xyz, before.xyz)


def test_text_model_round_trip_and_quaternions(tmp_path):
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    t = np.array([0.5, -1.0, 2.0])
    pts = rng.normal(size=(3, 3))
    write_text_model(
        tmp_path, [(800, 320.5, 240.5, 640, 480)], [("a.jpg", 0, R, t, [(10.5, 20.5, 0), (30, 40, 2)])], pts
    )
    m = read_model(tmp_path)
    im = m.images["a.jpg"]
    np.testing.assert_allclose(im.R, R, atol=1e-9)
    np.testing.assert_allclose(im.t, t)
    np.testing.assert_allclose(m.points[im.point], pts[[0, 2]])
    np.testing.assert_allclose(im.camera, [800, 320.5, 240.5, 640, 480])
    assert rotation_error_deg(R, R) == pytest.approx(0, abs=1e-5)
    q = quaternion(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12


def test_exif_focal_length_is_used(tmp_path):
    img = Image.new("RGB", (400, 300))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = 28  # 28 mm equivalent
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=exif)
    cam = intrinsics(400, 300, buf.getvalue())
    assert cam.source == "exif" and cam.f == pytest.approx(28 / 36 * 400)
    half = intrinsics(200, 150, buf.getvalue())  # a reduced decode of the same photo
    assert half.f == pytest.approx(28 / 36 * 200)
    prior = intrinsics(400, 300, None)
    assert prior.source == "prior" and prior.f == pytest.approx(480)


def test_missing_pycolmap_is_one_line(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pycolmap", None)
    with pytest.raises(ConfigError, match="needs pycolmap .* pip install pycolmap"):
        read_model(".")


def test_eval_scores_poses_against_the_true_ones(posed_city, city_index, tmp_path, capsys):
    root, index_dir = posed_city
    truth = str(root / "sparse_queries")
    assert cli(["eval", str(index_dir), str(root), "--out", str(tmp_path / "ev"), "--poses", truth]) == 0
    assert "poses (6 of 6 queries localized)" in capsys.readouterr().out
    pose = json.loads((tmp_path / "ev" / "results.json").read_text())["pose"]
    assert pose["queries"] == 6 and pose["median_position"] < 0.25 and pose["0.5/5"] >= 5 / 6, pose
    # an index without a model, and a model none of the queries is in, are said before any query runs
    assert cli(["eval", str(city_index), str(root), "--out", str(tmp_path / "e2"), "--poses", truth]) == 2
    assert "was built without --sfm" in capsys.readouterr().err
    assert (
        cli(
            [
                "eval",
                str(index_dir),
                str(root),
                "--out",
                str(tmp_path / "e3"),
                "--poses",
                str(root / "sparse"),
            ]
        )
        == 2
    )
    assert "none of the 6 queries is in the model" in capsys.readouterr().err


def test_correspondences_without_a_consistent_pose_are_refused(posed_city, monkeypatch):
    """2D-3D correspondences that no camera explains (3D points shuffled): no pose, and the reason."""
    import vpr.pose as pose_mod

    _, index_dir = posed_city
    rng = np.random.default_rng(1)
    n = 200
    fake = (np.arange(n), rng.uniform(-10, 10, (n, 3)) + [0, 0, 20], np.zeros(n, np.int64))
    monkeypatch.setattr(pose_mod, "correspondences", lambda *a, **k: fake)
    with Index.load(index_dir) as index:
        kpts = np.c_[rng.uniform(0, 640, (n, 2)), np.ones((n, 2))].astype(np.float32)
        cam = intrinsics(640, 480, None)
        pose, why = pose_mod.localize(index, kpts, None, [0], cam, pose_mod.default_conf)
    assert pose is None and why.startswith("no reliable pose: ") and f"of {n} correspondences" in why, why


def test_a_query_from_a_camera_of_the_model_gets_its_refined_focal_length(tmp_path):
    """A query whose EXIF focal length and aspect are a database camera's is posed with the focal length
    the model refined for that camera (Lund: 749 px for EXIF's 996), at any size and upright or not;
    another setting, no EXIF, or an index without the database photos' EXIF keeps the query's camera."""
    from vpr.index.scene import ImageScene, SceneArrays, write
    from vpr.pose import Intrinsics, calibrated

    eye, zero = np.eye(3), np.zeros(3)
    nominal = 996 / 1024  # EXIF's focal length over the longer side
    scenes = [
        ImageScene(eye, zero, np.array([749.0, 512, 384, 1024, 768]), np.zeros((2, 3)), nominal),
        ImageScene(eye, zero, np.array([751.0, 512, 384, 1024, 768]), np.zeros((1, 3)), nominal),
        ImageScene(eye, zero, np.array([300.0, 320, 240, 640, 480]), np.zeros((1, 3)), np.nan),
        None,
    ]
    write(tmp_path, scenes, [2, 1, 1, 3])
    offsets = np.array([0, 2, 3, 4, 7])
    arrays = SceneArrays.load(tmp_path, offsets)
    assert arrays.get(1).exif_focal == pytest.approx(nominal) and np.isnan(arrays.get(2).exif_focal)
    exif = Intrinsics(996.0, 512, 384, 1024, 768, "exif")
    cam = calibrated(exif, arrays)
    assert cam.source == "model" and cam.f == pytest.approx(750) and (cam.cx, cam.cy) == (512, 384)
    assert calibrated(Intrinsics(1992.0, 1024, 768, 2048, 1536, "exif"), arrays).f == pytest.approx(1500)
    upright = calibrated(Intrinsics(996.0, 384, 512, 768, 1024, "exif"), arrays)
    assert upright.source == "model" and upright.f == pytest.approx(750)
    for other in (
        Intrinsics(1494.0, 512, 384, 1024, 768, "exif"),  # zoomed: another setting
        Intrinsics(996.0, 512, 288, 1024, 576, "exif"),  # 16:9: another crop of the sensor
        Intrinsics(1228.8, 512, 384, 1024, 768, "prior"),  # no EXIF
    ):
        assert calibrated(other, arrays) is other
    assert calibrated(exif, None) is exif
    (tmp_path / "exif_focal.npy").unlink()  # an index built before the EXIF focal lengths were kept
    assert calibrated(exif, SceneArrays.load(tmp_path, offsets)) is exif
