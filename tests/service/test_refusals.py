"""Issue 54 items 6-7: values that were accepted wrongly or answered with a 500 or a traceback, each now a
one-line 4xx or refusal."""

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.main import create_app
from tests.helpers import jpg, query_paths
from vpr.cli import main as cli


def test_a_huge_integer_in_an_option_is_a_400_not_a_500(index_copy, city):
    data = query_paths(city)[0].read_bytes()
    with TestClient(create_app(Settings(index=str(index_copy)))) as c:
        for options in (
            '{"decisive_ratio": 1' + "0" * 400 + "}",
            '{"fusion": {"weights": {"bovw": 1' + "0" * 400 + "}}}",
            '{"fusion": {"weights": {"bovw": 0, "vlad": 0, "learned": 0, "lite1": 0, "lite2": 0}}}',
        ):
            r = c.post("/v1/query", files={"image": ("q.jpg", data)}, data={"options": options})
            assert r.status_code in (400, 422), (options[:40], r.status_code, r.text[:200])
            detail = r.json()["detail"]
            assert isinstance(detail, str) and len(detail) < 300 and "\n" not in detail, detail


@pytest.mark.parametrize("token", ["pässwörd", "two words", ""])
def test_a_token_that_no_header_can_carry_is_refused_at_start(index_copy, token, capsys, monkeypatch):
    monkeypatch.setenv("VPR_API_TOKEN", token)
    assert cli(["serve", str(index_copy), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "VPR_API_TOKEN must be printable ASCII without spaces" in err[0], err


def test_an_exif_gps_reference_that_is_no_hemisphere_is_refused(index_copy, tmp_path, vpr_log):
    from vpr.datasets import load_dataset

    bad = jpg(tmp_path / "photos" / "q.jpg", {1: "Q", 2: (55.0, 0.0, 0.0), 3: "E", 4: (13.0, 0.0, 0.0)})
    jpg(tmp_path / "photos" / "ok.jpg", {1: "S", 2: (55.0, 0.0, 0.0), 3: "W", 4: (13.0, 0.0, 0.0)})
    ds = load_dataset(tmp_path / "photos")
    assert [(im.lat, im.lon) for im in ds.database] == [(-55.0, -13.0)]
    assert (
        "skipped 1 images whose EXIF GPS is not a position (e.g. q.jpg: EXIF GPSLatitudeRef 'Q'"
        in vpr_log.text
    )
    with TestClient(create_app(Settings(index=str(index_copy)))) as c:
        r = c.post("/v1/images", files={"image": ("q.jpg", bad.read_bytes())})
        assert r.status_code == 422
        assert r.json()["detail"] == "q.jpg: EXIF GPSLatitudeRef 'Q' is neither N nor S; send lat and lon"


def test_compacting_an_index_whose_every_image_was_removed_says_why_it_does_nothing(index_copy):
    with TestClient(create_app(Settings(index=str(index_copy), compact_after_changes=0))) as c:
        for i in range(40):
            assert c.delete(f"/v1/images/{i}").status_code == 200
        r = c.post("/v1/admin/compact")
        assert r.status_code == 202 and r.json()["started"] is False
        assert r.json()["reason"].startswith("every image was removed")
        status = c.get("/v1/admin/compact").json()
        assert status["compactions"] == 0 and status["last"] is None
        compactor = c.app.state.vpr.compactor
        compactor.state.settings.compact_after_changes = 1
        assert compactor.due() is None  # nor is an automatic one started
    nothing = {"Authorization": "Bearer x"}
    with TestClient(create_app(Settings(index=str(index_copy), api_token="x"))) as c:
        assert c.post("/v1/admin/compact", headers=nothing).json()["started"] is False


def test_pruning_versions_takes_the_writers_lock(index_copy, capsys):
    from vpr.index import writer_lock

    with writer_lock(index_copy, "vpr serve"):
        assert cli(["versions", str(index_copy), "--prune", "0"]) == 2
    assert "is in use by vpr serve" in capsys.readouterr().err


def test_an_index_folder_moved_after_additions_still_shows_them(index_copy, city, tmp_path):
    """Issue 54 item 8: the paths of an addition's stored bytes were absolute, in the log and in the
    versions compaction wrote, so a moved index answered its thumbnails 404. They are relative now."""
    import json
    import shutil

    from vpr.cli import main as cli
    from vpr.index import Index

    photo = query_paths(city)[0].read_bytes()
    form = {"lat": "55.8", "lon": "13.3", "name": "new.jpg"}
    with TestClient(create_app(Settings(index=str(index_copy), compact_after_changes=0))) as c:
        first = c.post("/v1/images", files={"image": ("new.jpg", photo)}, data=form).json()["id"]
    line = (index_copy / "live" / "wal.log").read_text().splitlines()[-1]
    assert json.loads(line)["row"]["path"] == f"live/images/{first}.jpg"
    moved = tmp_path / "moved"
    shutil.move(str(index_copy), str(moved))
    with Index.load(moved) as index:
        assert index.get(first)["path"] == str(moved.resolve() / f"live/images/{first}.jpg")
    with TestClient(create_app(Settings(index=str(moved), compact_after_changes=0))) as c:
        assert c.get(f"/v1/images/{first}/thumbnail").status_code == 200
        second = c.post("/v1/images", files={"image": ("b.jpg", photo)}, data=form).json()["id"]
    assert cli(["compact", str(moved)]) == 0
    again = tmp_path / "again"
    shutil.move(str(moved), str(again))
    with Index.load(again) as index:
        for image_id in (first, second):
            assert index.get(image_id)["path"] == str(again.resolve() / f"live/images/{image_id}.jpg")
        assert index.missing_files()[0] == 0
    with TestClient(create_app(Settings(index=str(again)))) as c:
        assert c.get(f"/v1/images/{second}/thumbnail").status_code == 200
