"""Index build, load, query; recall on a synthetic city; corrupt files, resume, vocabulary reuse, CLI."""

import json
import shutil

import numpy as np
import pytest

from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.errors import ConfigError, DatasetError, ImageError, IndexError_
from vpr.evaluate import main as evaluate
from vpr.features import get_extractor
from vpr.index import Index, build
from vpr.index.store import current_version
from vpr.parallel import LocalEngine
from vpr.retrieval import Retriever


def test_recall_on_synthetic_city(city_index, city, tmp_path):
    report = evaluate(city_index, load_dataset(city), tmp_path / "eval", recall_values=(1, 5))
    recall = {(r["method"], r["stage"]): r["recall"]["1"] for r in report["results"]}
    for method in ("bovw", "vlad"):
        assert recall[(method, "ann")] >= 0.90, recall
        assert recall[(method, "exact")] >= 0.90, recall
    # the fusion weights follow real photographs, where the learned stream leads; on this synthetic
    # city RootSIFT leads, and decisive verification restores what the weighting gives up
    for method in ("bovw", "vlad", "netvlad", "fused"):
        assert recall[(method, "rerank")] >= 0.95, recall
        assert recall[(method, "rerank")] >= recall[(method, "ann")], recall


def test_manifest_and_layout(city_index):
    version = current_version(city_index)
    manifest = json.loads((version / "manifest.json").read_text())
    assert manifest["version"] == "v0001" and manifest["counts"]["images"] == 40
    assert manifest["config"]["features"]["name"] == "rootsift" and "numpy" in manifest["packages"]
    for rel in ("images.sqlite", "bovw/ptr.npy", "vlad/ann.faiss", "local/kpts.npy", "local/words.npy"):
        assert len(manifest["files"][rel]["sha256"]) == 64
    # the learned descriptor by default: its model travels with the index, checksummed like the rest
    for rel in ("netvlad/model.onnx", "netvlad/vectors.npy", "netvlad/encoder.json"):
        assert len(manifest["files"][rel]["sha256"]) == 64
    assert manifest["config"]["global"] == {"enabled": True, "colour": True}  # the city is in colour
    assert np.load(version / "netvlad" / "vectors.npy").shape == (40, 1920)
    assert not list(city_index.glob(".tmp-*")) and not list(city_index.glob(".work-*"))
    assert all(r["path"].startswith("/") for r in Index.load(city_index).images)  # usable from any cwd


def test_round_trip_and_query(city_index, city):
    index = Index.load(city_index)
    ds = load_dataset(city)
    retriever = Retriever(index)
    from vpr.images import read_gray

    res = retriever.query(read_gray(ds.queries[12].path), method="fused", top_k=5)
    assert res.matches[0].id == 12 and res.matches[0].inliers >= 30
    assert res.estimate is not None and res.estimate.confidence > 0.5
    assert abs(res.estimate.lat - ds.queries[12].lat) < 2e-4


def test_zero_keypoint_query_answers_empty(city_index):
    retriever = Retriever(Index.load(city_index))
    blank = np.full((480, 640), 127, np.uint8)
    for method in ("bovw", "vlad"):
        res = retriever.query(blank, method=method)
        assert res.matches == [] and res.estimate is None and res.num_keypoints == 0
    # the learned descriptor needs no keypoints: candidates, but nothing verifies, so no position
    res = retriever.query(blank, method="fused")
    assert len(res.matches) == 10 and res.estimate is None and res.num_keypoints == 0


def test_a_file_dropped_from_the_manifest_is_refused(city_index, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(city_index, copy)
    path = current_version(copy) / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["files"]["netvlad/model.onnx"]  # so a swapped model would load unchecked
    path.write_text(json.dumps(manifest))
    with pytest.raises(IndexError_, match=r"model.onnx: not listed in the manifest"):
        Index.load(copy)


def test_corrupt_file_is_refused(city_index, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(city_index, copy)
    target = current_version(copy) / "vlad" / "vectors.npy"
    data = bytearray(target.read_bytes())
    data[-10] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(IndexError_, match=r"vectors.npy: checksum mismatch"):
        Index.load(copy)
    (current_version(copy) / "bovw" / "ptr.npy").unlink()
    with pytest.raises(IndexError_, match="ptr.npy: file listed in the manifest is missing"):
        Index.load(copy)
    with pytest.raises(IndexError_, match="not a vpr index"):
        Index.load(tmp_path)


def test_image_table_reads_rows_on_demand(city_index, tmp_path):
    from vpr.index.store import ImageTable, write_images_db

    # ids with gaps (as after compaction), unknown positions, more rows than one page of iteration
    rows = [
        {"id": 3 * i, "path": f"/x/{i}.jpg", "name": f"{i}.jpg", "lat": None if i % 7 else 55.0 + i * 1e-6}
        for i in range(25_000)
    ]
    write_images_db(tmp_path / "images.sqlite", rows)
    table = ImageTable(tmp_path / "images.sqlite")
    assert len(table) == 25_000 and table.ids[:3].tolist() == [0, 3, 6]
    assert table[2]["id"] == 6 and table[2]["path"] == "/x/2.jpg" and table[7]["lat"] == 55.0 + 7e-6
    assert np.isnan(table.latlon[1]).all() and table.latlon[7, 0] == 55.0 + 7e-6
    assert table.position(9) == 3 and table.position(10) is None and table.position(10**9) is None
    assert [r["id"] for r in table] == [r["id"] for r in rows]  # iterated across pages, in order
    picked = [24_999, 0, 7, *range(100, 1300)]  # more than one IN (...) query, in the order asked
    assert [r["id"] for r in table.rows(picked)] == [3 * p for p in picked]
    table.close()
    (tmp_path / "bad.sqlite").write_bytes(b"not a database")
    with pytest.raises(IndexError_, match="bad.sqlite: unreadable image table"):
        ImageTable(tmp_path / "bad.sqlite")
    index = Index.load(city_index)
    assert index.positions_of(np.array([0, 3, 10**9])).tolist() == [0, 3, -1]
    assert index.row(3)["id"] == 3 and index.get(10**9) is None


def test_vocabulary_reuse_and_resume(city_index, city, tmp_path, monkeypatch):
    ds = load_dataset(city)
    ds.database = ds.database[:12]
    out = tmp_path / "small"
    conf = config.resolve("default", {"global": {"enabled": False}})
    version = build.main(conf, ds, out, vocabulary=city_index, workers=1)
    manifest = json.loads((version / "manifest.json").read_text())
    assert manifest["vocabulary_from"] == str(city_index)
    assert manifest["counts"]["bovw_words"] == Index.load(city_index).books.bovw.size
    # a second build of the same data reuses cached features when the first was interrupted
    calls = []
    real = build._extract_chunk
    monkeypatch.setattr(build, "_extract_chunk", lambda paths: calls.append(len(paths)) or real(paths))
    work = build._work_dir(out, [im.path for im in ds.database], build.work_key(conf, None))
    inline = LocalEngine(1)
    build.extract_features([im.path for im in ds.database], conf["features"], work, inline)
    assert calls == [12]
    build.extract_features([im.path for im in ds.database], conf["features"], work, inline)
    assert calls == [12]  # nothing extracted twice
    v2 = build.main(conf, ds, out, vocabulary=city_index, workers=1)
    assert v2.name == "v0002" and current_version(out) == v2 and calls == [12]


def test_unreadable_images_are_skipped(city, tmp_path):
    ds = load_dataset(city)
    ds.database = ds.database[:10]
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff garbage")
    ds.database.append(type(ds.database[0])(bad, 55.7, 13.19))
    version = build.main(config.resolve("default"), ds, tmp_path / "idx", workers=1)
    manifest = json.loads((version / "manifest.json").read_text())
    assert manifest["counts"]["images"] == 10 and manifest["skipped"] == [str(bad)]


def test_too_small_database(city, tmp_path):
    ds = load_dataset(city)
    ds.database = ds.database[:0]
    with pytest.raises(DatasetError, match="no database images"):
        build.main(config.resolve("default"), ds, tmp_path / "idx")


def test_out_must_be_a_folder(city, city_index, tmp_path, capsys):
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    assert cli(["index", str(city), "--out", str(afile)]) == 2
    assert f"{afile}: exists and is not a folder (--out names a folder" in capsys.readouterr().err
    assert cli(["eval", str(city_index), str(city), "--out", str(afile), "--limit", "1"]) == 2
    assert f"{afile}: exists and is not a folder" in capsys.readouterr().err
    assert afile.read_text() == "mine"
    assert cli(["serve", str(tmp_path / "none")]) == 2  # not an index: nothing is created there
    assert "not a vpr index" in capsys.readouterr().err and not (tmp_path / "none").exists()
    assert cli(["query", str(city_index), str(afile)]) == 2
    assert "notes.txt: not a readable image (unknown or unsupported format)" in capsys.readouterr().err


def test_bad_set_option(city, tmp_path, capsys):
    assert cli(["index", str(city), "--out", str(tmp_path / "i"), "--set", "{vlad: 1"]) == 2
    assert "--set: not valid JSON" in capsys.readouterr().err
    assert cli(["index", str(city), "--out", str(tmp_path / "i"), "--set", '{"vald": {}}']) == 2
    assert "unknown configuration key 'vald'" in capsys.readouterr().err
    # values a component would choke on are refused before any work, naming the key
    for override, message in [
        ('{"features": {"first_octave": 2}}', "features.first_octave must be -1 or 0, got 2"),
        ('{"features": {"max_keypoints": 0}}', "features.max_keypoints must be an integer >= 1, got 0"),
        ('{"features": {"double_below": "x"}}', "features.double_below must be an integer >= 0"),
        ('{"bovw": {"words": 0}}', "bovw.words must be an integer >= 2, got 0"),
        ('{"bovw": {"stop_fraction": 2}}', "bovw.stop_fraction must be a number >= 0 and < 1, got 2"),
        ('{"vlad": {"pca_dim": "big"}}', "vlad.pca_dim must be an integer >= 1, got 'big'"),
        ('{"vlad": {"factory": "IVFx"}}', "invalid faiss factory string 'IVFx': could not parse"),
        ('{"milvus": {"index": "IVF"}}', "milvus.index must be auto, FLAT or HNSW, got 'IVF'"),
        ('{"bovw": 5}', "bovw must be an object, got 5"),
    ]:
        assert cli(["index", str(city), "--out", str(tmp_path / "i"), "--set", override]) == 2
        assert message in capsys.readouterr().err, override
    assert not (tmp_path / "i").exists()


def test_registry_errors():
    with pytest.raises(ConfigError, match=r"unsupported features: 'surf' not in \{rootsift"):
        get_extractor("surf")
    with pytest.raises(ConfigError, match="unknown preset"):
        config.resolve("huge")
    with pytest.raises(ConfigError, match="unknown configuration key 'vald'"):
        config.resolve("default", {"vald": {}})


def test_first_octave_zero_finds_blobs_where_they_are(city):
    """Gaussian blobs at known sub-pixel centres: keypoints of the halved-input scale space land on them
    (OpenCV's own doubled octave is 0.25 px off; the mapping back corrects it)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    centres = np.array(
        [
            (40 + 80 * i + rng.uniform(-5, 5), 40 + 80 * j + rng.uniform(-5, 5))
            for j in range(6)
            for i in range(8)
        ]
    )
    img = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * rng.uniform(3, 6) ** 2)) for x, y in centres)
    f = get_extractor("rootsift")(np.clip(img * 200 + 20, 0, 255).astype(np.uint8))
    d = np.linalg.norm(f.kpts[:, None, :2] - centres[None], axis=2)
    on_blob = d.min(axis=1) < 3
    err = f.kpts[on_blob, :2] - centres[d.argmin(axis=1)[on_blob]]
    assert len(np.unique(d.argmin(axis=1)[on_blob])) >= 0.9 * len(centres), "nearly every blob is found"
    assert np.abs(err.mean(axis=0)).max() < 0.05 and np.median(np.linalg.norm(err, axis=1)) < 0.1, err
    # the full scale space finds the same image's keypoints, and more of them
    import cv2

    from vpr.images import read_gray

    gray = read_gray(load_dataset(city).database[3].path)
    ours, doubled = get_extractor("rootsift")(gray), get_extractor("rootsift", {"first_octave": -1})(gray)
    assert ours.size == doubled.size == (640, 480) and 200 < len(ours) < len(doubled)
    # a small image (a 64 x 32 frame) is doubled anyway: the same keypoints as the full scale space
    tiny = cv2.resize(gray, (64, 32), interpolation=cv2.INTER_AREA)
    a, b = get_extractor("rootsift")(tiny), get_extractor("rootsift", {"first_octave": -1})(tiny)
    assert len(a) > 5 and np.array_equal(a.kpts, b.kpts)
    with pytest.raises(ConfigError, match="first_octave must be -1 or 0"):
        get_extractor("rootsift", {"first_octave": 1})


def test_index_from_before_the_recorded_sift_options_queries_as_built(city_index, tmp_path):
    copy = tmp_path / "old"
    shutil.copytree(city_index, copy)
    path = current_version(copy) / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["config"]["features"] = {"name": "rootsift", "resize_max": 640, "max_keypoints": 2000}
    path.write_text(json.dumps(manifest))
    extractor = Index.load(copy).extractor
    assert (extractor.conf.first_octave, extractor.conf.contrast_threshold) == (-1, 0.02)
    assert Index.load(city_index).extractor.conf.first_octave == 0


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
