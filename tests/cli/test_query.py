"""vpr.cli.query: `vpr query` output and errors."""

import csv
import json
import shutil
from pathlib import Path

import pytest

from tests.helpers import query_paths
from vpr.cli import main as cli


def test_abstain_reasons_say_what_a_user_can_act_on(city_index, city, capsys, tmp_path):
    q = str(query_paths(city)[0])
    far = ["--lat", "48.85", "--lon", "2.35", "--radius-m", "1000", "--json"]  # Paris; the city is in Lund
    assert cli(["query", str(city_index), q, *far]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (
        out["matches"] == []
        and out["abstain_reason"] == "no database image within 1000 m of the prior (48.850000, 2.350000)"
    )
    import cv2
    import numpy as np

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((240, 320), 127, np.uint8))
    assert cli(["query", str(city_index), str(blank), "--method", "bovw", "--json"]) == 0
    assert (
        json.loads(capsys.readouterr().out)["abstain_reason"]
        == "the query has no local features, which method bovw needs"
    )


def test_prior_needs_both_coordinates(city_index, city, capsys):
    q = min((city / "images" / "test" / "queries").glob("*.jpg"))
    assert cli(["query", str(city_index), str(q), "--lat", "55.7"]) == 2
    assert "a position prior needs both --lat and --lon" in capsys.readouterr().err


def test_cli_query_json(city_index, city, capsys, tmp_path):
    q = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[3]
    assert cli(["query", str(city_index), str(q), "--method", "vlad", "--top-k", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["matches"]) == 3 and {"id", "name", "lat", "lon", "score"} <= set(out["matches"][0])
    assert out["matches"][0]["id"] == 3 and out["estimate"]["uncertainty_m"] > 0
    assert cli(["query", str(city_index), str(q), "--top-k", "1", "--json", "--inliers"]) == 0
    best = json.loads(capsys.readouterr().out)["matches"][0]
    assert len(best["inlier_matches"]) == best["inliers"] and len(best["model"]) == 3
    assert cli(["query", str(city_index), str(q), "--no-rerank", "--show", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").stat().st_size > 10_000
    not_image = tmp_path / "x.jpg"
    not_image.write_text("hello")
    assert cli(["query", str(city_index), str(not_image)]) == 2
    assert "not a readable image" in capsys.readouterr().err
    assert cli(["query", str(tmp_path), str(q)]) == 2
    assert "not a vpr index" in capsys.readouterr().err


def test_a_folder_of_queries_writes_csv_pairs_and_geojson(city_index, city, tmp_path, capsys):
    folder = tmp_path / "q"
    folder.mkdir()
    for p in query_paths(city)[:3]:
        shutil.copy(p, folder / p.name)
    (folder / "broken.jpg").write_text("not an image")
    out = [
        f"--{k}={tmp_path / f'out.{e}'}"
        for k, e in (("csv", "csv"), ("pairs", "txt"), ("geojson", "geojson"))
    ]
    root = ["--image-root", str(tmp_path.parent.parent)]  # holds the queries and the city's database
    assert cli(["query", str(city_index), str(folder), "--top-k", "2", *out, *root]) == 0
    text, err = capsys.readouterr()
    assert len(text.splitlines()) == 3 and "skipped" in err and "broken.jpg" in err
    rows = list(csv.DictReader((tmp_path / "out.csv").open()))
    assert len(rows) == 6 and rows[0]["rank"] == "1" and rows[0]["query"] == query_paths(city)[0].name
    assert rows[0]["id"] == "0"  # the city's query i shows place i
    pairs = [line.split() for line in (tmp_path / "out.txt").read_text().splitlines()]
    assert len(pairs) == 6 and all((tmp_path.parent.parent / n).is_file() for pair in pairs for n in pair)
    assert Path(pairs[0][0]).name == query_paths(city)[0].name and Path(pairs[0][1]).name == rows[0]["name"]
    geo = json.loads((tmp_path / "out.geojson").read_text())
    assert geo["type"] == "FeatureCollection" and len(geo["features"]) == 3
    lon, lat = geo["features"][0]["geometry"]["coordinates"]
    assert abs(lat - 55.70) < 0.05 and abs(lon - 13.19) < 0.05  # GeoJSON order: lon, lat


def test_show_mistakes_are_one_line_errors_before_any_work(city_index, city, tmp_path, capsys):
    q = str(query_paths(city)[0])
    for target, message in (
        (tmp_path / "drawing", "needs an image extension (.png"),
        (tmp_path / "missing" / "d.png", "the folder"),
        (Path("/proc/x.png"), "could not write /proc/x.png"),
    ):
        assert cli(["query", str(city_index), q, "--show", str(target)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and "wrote" not in err
    assert not (tmp_path / "missing").exists()
    folder = str(query_paths(city)[0].parent)
    assert cli(["query", str(city_index), folder, "--show", str(tmp_path / "d.png")]) == 2
    assert "--show draws one query" in capsys.readouterr().err


def test_an_index_without_positions_answers_similar_images(tmp_path, city, capsys):
    folder = tmp_path / "plain"
    folder.mkdir()
    for i, p in enumerate(sorted((city / "images" / "test" / "database").glob("*.jpg"))[:12]):
        shutil.copy(p, folder / f"img{i:02d}.jpg")  # other names: no @UTM@ positions
    assert cli(["index", str(folder), "--out", str(tmp_path / "idx"), "--no-cnn", "--preset", "small"]) == 0
    err = capsys.readouterr().err
    assert "none of the 12 images has EXIF GPS tags: reading them without positions" in err
    q = sorted(folder.glob("*.jpg"))[4]
    assert cli(["query", str(tmp_path / "idx"), str(q), "--json", "--top-k", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["matches"][0]["name"] == q.name and out["matches"][0]["lat"] is None
    assert out["estimate"] is None
    assert (
        out["abstain_reason"]
        == "the index has no positions (lat/lon): it answers similar images, never a position"
    )


def test_pairs_of_a_folder_against_its_own_index_feed_hloc_and_colmap_unchanged(tmp_path, city, capsys):
    """Two images named alike in different subfolders stay two names; every name exists under the root
    the log states; no image is paired with itself; each query keeps its top-k other images."""
    folder = tmp_path / "photos"
    db = sorted((city / "images" / "test" / "database").glob("*.jpg"))[:10]
    for i, p in enumerate(db):
        sub = folder / ("a" if i % 2 else "b")
        sub.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, sub / ("x.jpg" if i in (0, 1) else f"img{i:02d}.jpg"))
    assert cli(["index", str(folder), "--out", str(tmp_path / "idx"), "--no-cnn", "--preset", "small"]) == 0
    pairs_file = tmp_path / "pairs.txt"
    capsys.readouterr()
    args = ["query", str(tmp_path / "idx"), str(folder), "--top-k", "3", "--pairs", str(pairs_file)]
    assert cli(args) == 0
    assert f"names are relative to {folder.resolve()} (--image-root)" in capsys.readouterr().err
    # hloc's parser (match_features, pairs_from_retrieval): `q, db = line.split()` per line
    pairs = [tuple(line.split()) for line in pairs_file.read_text().rstrip("\n").split("\n")]
    assert all(len(p) == 2 for p in pairs) and len(pairs) == 10 * 3
    assert all(a != b for a, b in pairs)  # no self-pairs
    assert all((folder / n).is_file() for p in pairs for n in p)
    assert {"a/x.jpg", "b/x.jpg"} <= {n for p in pairs for n in p}
    assert all(sum(a == q for a, _ in pairs) == 3 for q in {a for a, _ in pairs})
    # --image-root elsewhere: names relative to it; a root that does not hold both sides is refused
    assert cli([*args, "--image-root", str(tmp_path)]) == 0
    assert pairs_file.read_text().startswith("photos/")
    assert cli([*args, "--image-root", str(folder / "a")]) == 2
    assert "is not under it; give a folder that holds both sides" in capsys.readouterr().err
    assert cli(["query", str(tmp_path / "idx"), str(folder), "--image-root", str(tmp_path)]) == 2
    assert "--image-root names the folder of --pairs" in capsys.readouterr().err


def test_global_descriptors_in_hlocs_layout(city_index, tmp_path, capsys):
    h5py = pytest.importorskip("h5py")
    out = tmp_path / "global.h5"
    assert cli(["images", "export", str(city_index), "--out", str(out)]) == 0
    with h5py.File(out, "r") as f:  # hloc's list_h5_names and get_descriptors read it this way
        names = []
        f.visititems(
            lambda name, obj: (
                names.append(obj.parent.name.strip("/")) if isinstance(obj, h5py.Dataset) else None
            )
        )
        assert len(names) == 40 and all(n.endswith(".jpg") for n in names)
        v = f[names[0]]["global_descriptor"][()]
        assert v.dtype == "float32" and v.shape == (1920,) and abs(float((v**2).sum()) - 1) < 1e-3


def _near(out, place_of_frame, tol=1):
    """The best match of a frame answer is the frame's own place (city names carry the place index)."""
    best = out["matches"][0]["name"]
    return abs(int(best.split("@")[7].split("p")[-1]) - place_of_frame) <= tol


def test_a_folder_of_frames_is_matched_as_a_sequence(city_index, city, tmp_path, capsys):
    folder = tmp_path / "drive"
    folder.mkdir()
    frames = query_paths(city)[:12]
    for p in frames:
        shutil.copy(p, folder / p.name)
    (folder / "broken.jpg").write_text("not an image")  # skipped with a warning, the run goes on
    out_csv = tmp_path / "seq.csv"
    args = ["query", str(city_index), str(folder), "--sequence", "4", "--json", "--top-k", "3"]
    assert cli([*args, "--csv", str(out_csv), "--geojson", str(tmp_path / "seq.geojson")]) == 0
    captured = capsys.readouterr()
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert [a["frame"] for a in lines] == list(range(1, 13))
    assert [a["sequence_frames"] for a in lines] == [1, 2, 3] + [4] * 9  # the first frames use what they have
    assert all(_near(a, i) for i, a in enumerate(lines)) and lines[0]["sequence_length"] == 4
    assert (
        lines[5]["position"]["lat"] == lines[5]["matches"][0]["lat"] and "sequence" in lines[5]["timings_ms"]
    )
    assert "broken.jpg" in captured.err
    assert len(list(csv.DictReader(out_csv.open()))) == 12 * 3
    points = json.loads((tmp_path / "seq.geojson").read_text())["features"]
    assert len(points) == 12 and points[0]["properties"]["sequence_frames"] == 1


def test_a_video_is_matched_as_a_sequence_frame_by_frame(city_index, city, tmp_path, capsys):
    import cv2

    frames = [cv2.imread(str(p)) for p in query_paths(city)[:16]]
    h, w = frames[0].shape[:2]
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (w, h))
    for f in frames:
        writer.write(cv2.resize(f, (w, h)))
    writer.release()
    assert (
        cli(["query", str(city_index), str(video), "--stride", "2"]) == 0
    )  # every other frame: double speed
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 8 and lines[0].startswith("drive.avi#0: #") and lines[-1].endswith("(8 frames)")
    assert cli(["query", str(city_index), str(video), "--json"]) == 0
    answers = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(answers) == 16 and sum(_near(a, i) for i, a in enumerate(answers)) >= 15


def test_sequence_query_errors(city_index, city, tmp_path, capsys):
    q = query_paths(city)[0]
    for extra, message in [
        ([str(q), "--sequence", "5"], "--sequence needs a folder of frames or a video file"),
        ([str(tmp_path / "none.mp4")], "none.mp4: no such file or folder"),
        ([str(city), "--sequence", "3", "--lat", "1", "--lon", "2"], "a position prior (--lat/--lon) is not"),
        ([str(city), "--sequence", "3", "--show", str(tmp_path / "s.png")], "--show draws one query"),
    ]:
        assert cli(["query", str(city_index), *extra]) == 2, extra
        assert message in capsys.readouterr().err, extra
    fake = tmp_path / "fake.mp4"
    fake.write_bytes(b"\0" * 1000)
    assert cli(["query", str(city_index), str(fake)]) == 2
    assert "OpenCV cannot open this video" in capsys.readouterr().err


def test_an_interrupted_folder_query_writes_what_it_answered(city_index, city, tmp_path, capsys, monkeypatch):
    from vpr.retrieval import Retriever

    folder = tmp_path / "q"
    folder.mkdir()
    for p in query_paths(city)[:4]:
        shutil.copy(p, folder / p.name)
    real, calls = Retriever.query, []

    def query(self, *a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # Ctrl-C during the third query
        return real(self, *a, **kw)

    monkeypatch.setattr(Retriever, "query", query)
    out = tmp_path / "top.csv"
    assert cli(["query", str(city_index), str(folder), "--top-k", "2", "--csv", str(out)]) == 130
    assert "interrupted after 2 of 4 queries: wrote their answers" in capsys.readouterr().err
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 4 and {r["query"] for r in rows} == {p.name for p in query_paths(city)[:2]}


def test_show_draws_every_match_in_colour_with_the_evidence_that_decided(city_index, city, tmp_path):
    import cv2
    import numpy as np

    q = str(query_paths(city)[5])
    out = tmp_path / "s.png"
    # nothing decisive for RootSIFT (an unreachable inlier count), every top candidate a near-tie: XFeat decides
    opts = '{"query": {"verification": {"min_inliers": 100000}, "tiebreak": {"margin_sigma": 50}}}'
    assert cli(["query", str(city_index), q, "--show", str(out), "--top-k", "4", "--set", opts]) == 0
    img = cv2.imread(str(out))
    assert img.shape[0] == 4 * 320  # every match answered, one row each
    b, g, r = (img[..., i].astype(int) for i in range(3))
    assert (np.abs(b - r) > 30).mean() > 0.05  # colour, not grey
    cyan = (b > 200) & (g > 170) & (r < 80)  # XFeat's inlier lines
    assert cyan.sum() > 200
