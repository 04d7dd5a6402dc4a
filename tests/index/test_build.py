"""vpr.index.build: the default index, its layout, resume, vocabulary reuse, bad databases."""

import json
import shutil

import numpy as np
import pytest

from tests.helpers import jpg, query_paths
from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.errors import DatasetError, VprIndexError
from vpr.evaluation import main as evaluate
from vpr.index import Index, build, extract
from vpr.index.store import current_version
from vpr.parallel import LocalEngine


def test_recall_on_synthetic_city(city_index, city, tmp_path):
    report = evaluate(city_index, load_dataset(city), tmp_path / "eval", recall_values=(1, 5))
    recall = {(r["method"], r["stage"]): r["recall"]["1"] for r in report["results"]}
    for method in ("bovw", "vlad"):
        assert recall[(method, "ann")] >= 0.90, recall
        assert recall[(method, "exact")] >= 0.90, recall
    # the fusion weights follow real photographs, where the learned stream leads; on this synthetic
    # city RootSIFT leads, and decisive verification restores what the weighting gives up
    for method in ("bovw", "vlad", "learned", "fused"):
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
    assert manifest["config"]["learned"] == {
        "enabled": True,
        "kinds": ["learned"],
        "colour": True,
        "factory": "auto",
        "nprobe": "auto",
    }  # in colour
    assert np.load(version / "netvlad" / "vectors.npy").shape == (40, 1920)
    assert not list(city_index.glob(".tmp-*")) and not list(city_index.glob(".work-*"))
    assert all(r["path"].startswith("/") for r in Index.load(city_index).images)  # usable from any cwd


def test_vocabulary_reuse_and_resume(city_index, city, tmp_path, monkeypatch):
    ds = load_dataset(city)
    ds.database = ds.database[:12]
    out = tmp_path / "small"
    conf = config.resolve("default", {"learned": {"enabled": False}})
    version = build.main(conf, ds, out, vocabulary=city_index, workers=1)
    manifest = json.loads((version / "manifest.json").read_text())
    assert manifest["vocabulary_from"] == str(city_index)
    assert manifest["counts"]["bovw_words"] == Index.load(city_index).books.bovw.size
    # a second build of the same data reuses cached features when the first was interrupted
    calls = []
    real = extract._extract_chunk
    monkeypatch.setattr(extract, "_extract_chunk", lambda paths: calls.append(len(paths)) or real(paths))
    work = extract.work_dir(out, [im.path for im in ds.database], extract.work_key(conf, None))
    inline = LocalEngine(1)
    extract.extract_features([im.path for im in ds.database], conf["features"], work, inline)
    assert calls == [12]
    extract.extract_features([im.path for im in ds.database], conf["features"], work, inline)
    assert calls == [12]  # nothing extracted twice
    v2 = build.main(conf, ds, out, vocabulary=city_index, workers=1, force=True)
    assert v2.name == "v0002" and current_version(out) == v2 and calls == [12]


def test_the_same_inputs_build_nothing_new(city, tmp_path, vpr_log):
    ds = load_dataset(city)
    ds.database = ds.database[:12]
    conf = config.resolve("default", {"learned": {"enabled": False}})
    out = tmp_path / "idx"
    v1 = build.main(conf, ds, out, workers=1)
    assert build.main(conf, ds, out, workers=1) == v1 and not (out / "v0002").exists()
    assert f"{out} is up to date: v0001 indexes the same images" in vpr_log.text
    # another option, another image list, or a changed file: a new version
    assert (
        build.main(config.resolve("default", {"learned": {"enabled": False}, "seed": 1}), ds, out).name
        == "v0002"
    )
    ds.database = ds.database[:11]
    assert (
        build.main(config.resolve("default", {"learned": {"enabled": False}, "seed": 1}), ds, out).name
        == "v0003"
    )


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


def test_the_build_summary_counts_every_skip_and_says_what_was_sized_to_the_data(tmp_path, city, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, p in enumerate(sorted((city / "images" / "test" / "database").glob("*.jpg"))[:12]):
        shutil.copy(p, folder / f"p{i:02d}.jpg")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")  # the reader skips it
    assert cli(["index", str(folder), "--out", str(tmp_path / "idx"), "--no-cnn", "--preset", "small"]) == 0
    err = capsys.readouterr().err
    summary = next(line for line in err.splitlines() if "published" in line)
    assert ": 12 images, 1 skipped," in summary
    assert "sized to the data: a " in summary and "-word vocabulary (of 4096" in summary
    assert "VLAD 11-d (of 256: PCA needs more images than dimensions)" in summary
    assert "extract: 100%" in err and "vocabulary: 100%" in err  # progress bars that end at 100%
    assert '"features"' not in err  # the whole configuration is logged at debug only
    assert "reuse a larger vocabulary" not in err


def _small_copy(city, folder, n):
    """n of the city's database photos copied into a plain folder (an exif folder of another name)."""
    folder.mkdir()
    for i, p in enumerate(sorted((city / "images" / "test" / "database").glob("*.jpg"))[:n]):
        shutil.copy(p, folder / p.name)
    return folder


def test_a_rebuild_onto_unfolded_live_changes_is_refused_then_discards_them_without_reusing_ids(
    city, tmp_path, capsys
):
    from vpr.index import writer_lock

    ds = load_dataset(city)
    first, rest = ds.database[:12], ds.database[12:16]
    conf = config.resolve("small", {"learned": {"enabled": False}})
    out = tmp_path / "idx"
    ds.database = first
    build.main(conf, ds, out, workers=1)
    photo = query_paths(city)[3]
    assert cli(["images", "add", str(out), str(photo), "--lat", "55.8", "--lon", "13.3"]) == 0
    assert "as #12" in capsys.readouterr().out
    ds.database = first + rest
    with pytest.raises(VprIndexError, match=r"1 addition\(s\) and 0 removal\(s\) that no version holds yet"):
        build.main(conf, ds, out, workers=1)
    with Index.load(out) as index:  # untouched: the acknowledged addition is still there
        assert index.version == "v0001" and index.get(12)["name"] == photo.name and len(index) == 13
    # while a server holds the index, a build is refused like `vpr compact`
    with writer_lock(out, "vpr serve"), pytest.raises(VprIndexError, match="in use by vpr serve"):
        build.main(conf, ds, out, workers=1, discard_changes=True)
    build.main(conf, ds, out, workers=1, discard_changes=True)
    with Index.load(out) as index:
        ids = [int(i) for i in index.images.ids]
        # the same photos keep their ids; the new ones get fresh ids, never the discarded addition's 12
        assert ids == list(range(12)) + [13, 14, 15, 16] and index.num_added == 0
        assert [index.get(i)["path"] for i in ids] == [str(im.path.resolve()) for im in first + rest]
        assert (out / "live" / "wal.log").read_bytes() == b""
    assert cli(["images", "add", str(out), str(photo), "--lat", "55.8", "--lon", "13.3"]) == 0
    assert "as #17" in capsys.readouterr().out
    assert cli(["images", "rm", str(out), "15"]) == 0
    with Index.load(out) as index:
        assert index.get(15) is None and index.get(17)["name"] == photo.name and len(index) == 16
    # the CLI says the same in one line, naming the way out
    assert cli(["index", str(city), "--out", str(out), "--no-cnn", "--preset", "small"]) == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert last.startswith("vpr: error: ") and "`vpr compact" in last and "--discard-changes" in last
    # after compaction a rebuild from a dataset without the addition, or with the removed photo, would
    # drop acknowledged changes (issue 41): refused, naming them; --discard-changes does it on purpose
    assert cli(["compact", str(out)]) == 0
    ds.database = first + rest
    refused = (
        r"v0003 holds 1 addition\(s\) and 1 removal\(s\) that the dataset does not have \(e\.g\. id 17\)"
    )
    with pytest.raises(VprIndexError, match=refused):
        build.main(conf, ds, out, workers=1)
    ds.database = first
    with pytest.raises(VprIndexError, match=r"1 addition\(s\) and 0 removal\(s\) that the dataset does not"):
        build.main(conf, ds, out, workers=1)
    with Index.load(out) as index:
        assert index.version == "v0003" and index.get(17)["name"] == photo.name
    build.main(conf, ds, out, workers=1, discard_changes=True)
    with Index.load(out) as index:
        assert [int(i) for i in index.images.ids] == list(range(12)) and index.next_id() == 18
        assert index.manifest["folded_seq"] == 3  # 1 discarded, then one add and one rm


def test_an_index_is_never_read_as_a_dataset(city, tmp_path, capsys):
    photos = _small_copy(city, tmp_path / "photos", 12)
    inside = photos / "idx"
    assert cli(["index", str(photos), "--out", str(inside), "--no-cnn", "--preset", "small"]) == 2
    assert "is inside the dataset folder" in capsys.readouterr().err and not inside.exists()
    out = tmp_path / "idx"
    assert cli(["index", str(photos), "--out", str(out), "--no-cnn", "--preset", "small"]) == 0
    assert cli(["dataset", "info", str(out)]) == 2
    assert "this is a vpr index, not a dataset" in capsys.readouterr().err
    # an index that was put inside a photo folder (moved there) is not read as photos of it
    shutil.move(out, inside)
    jpg(inside / "live" / "images" / "12.jpg")
    assert len(load_dataset(photos, format="exif").database) == 12


def test_a_build_killed_at_any_point_leaves_the_index_and_its_acknowledged_changes(
    index_copy, city, tmp_path
):
    """kill -9 of `vpr index` onto a live index, at several points of its run: the current version and
    every acknowledged change stay; the next build publishes and removes the killed one's staging."""
    import os
    import signal
    import subprocess
    import sys
    import time

    with Index.load(index_copy) as index:
        assert index.remove(7)
    assert cli(["compact", str(index_copy)]) == 0  # the removal is in v0002 now
    cmd = [sys.executable, "-m", "vpr.cli", "index", str(city), "--out", str(index_copy), "--workers", "1"]
    for delay in (2.0, 6.0):
        proc = subprocess.Popen(
            [*cmd, "--force", "--discard-changes"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        with Index.load(index_copy) as index:  # whatever the build had reached, the index loads whole
            if index.version == "v0002":
                assert index.get(7) is None and len(index) == 39
            else:  # it published before the kill: a complete new version of the dataset
                assert len(index) == 40 and index.manifest["counts"]["images"] == 40
    assert cli(["index", str(city), "--out", str(index_copy), "--force", "--discard-changes"]) == 0
    assert not list(index_copy.glob(".tmp-*"))
    with Index.load(index_copy) as index:
        # the removed photo is indexed again under a new id: id 7 is never handed out twice
        assert [int(i) for i in index.images.ids] == [*range(7), *range(8, 41)]
