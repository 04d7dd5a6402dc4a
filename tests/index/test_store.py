"""vpr.index.store: checksummed versions, the image table."""

import json
import shutil

import numpy as np
import pytest

from vpr.errors import VprIndexError
from vpr.index import Index
from vpr.index.store import current_version


def test_a_file_dropped_from_the_manifest_is_refused(city_index, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(city_index, copy)
    path = current_version(copy) / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["files"]["netvlad/model.onnx"]  # so a swapped model would load unchecked
    path.write_text(json.dumps(manifest))
    with pytest.raises(VprIndexError, match=r"model.onnx: not listed in the manifest"):
        Index.load(copy)


def test_corrupt_file_is_refused(city_index, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(city_index, copy)
    target = current_version(copy) / "vlad" / "vectors.npy"
    data = bytearray(target.read_bytes())
    data[-10] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(VprIndexError, match=r"vectors.npy: checksum mismatch"):
        Index.load(copy)
    (current_version(copy) / "bovw" / "ptr.npy").unlink()
    with pytest.raises(VprIndexError, match="ptr.npy: file listed in the manifest is missing"):
        Index.load(copy)
    with pytest.raises(VprIndexError, match="not a vpr index"):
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
    assert table.pos_of(9) == 3 and table.pos_of(10) is None and table.pos_of(10**9) is None
    assert [r["id"] for r in table] == [r["id"] for r in rows]  # iterated across pages, in order
    picked = [24_999, 0, 7, *range(100, 1300)]  # more than one IN (...) query, in the order asked
    assert [r["id"] for r in table.rows(picked)] == [3 * p for p in picked]
    table.close()
    (tmp_path / "bad.sqlite").write_bytes(b"not a database")
    with pytest.raises(VprIndexError, match="bad.sqlite: unreadable image table"):
        ImageTable(tmp_path / "bad.sqlite")
    index = Index.load(city_index)
    assert index.pos_of_ids(np.array([0, 3, 10**9])).tolist() == [0, 3, -1]
    assert index.row(3)["id"] == 3 and index.get(10**9) is None


def test_an_index_written_before_the_renames_loads_queries_and_compacts(index_copy, city, capsys):
    """Manifests of earlier versions: `global` for the learned descriptor, the tie-break's extraction and
    rule in one `tiebreak` section, no `query` section, `netvlad_from`; the vectors in netvlad/ as ever."""
    import json

    from vpr.cli import main as cli
    from vpr.datasets import load_dataset
    from vpr.index import Index, store

    path = store.current_version(index_copy) / "manifest.json"
    m = json.loads(path.read_text())
    conf = m["config"]
    conf["global"] = conf.pop("learned")
    conf["tiebreak"] = {**conf.pop("xfeat"), "candidates": 4, "margin_sigma": 0.5, "min_inliers": 12}
    del conf["query"]
    m["netvlad_from"] = m.pop("learned_from")
    path.write_text(json.dumps(m))
    with Index.load(index_copy) as index:
        assert "learned" in index.kinds and index.xfeat is not None
        assert index.conf["query"]["tiebreak"]["margin_sigma"] == 0.5  # the rule it was built with
    q = str(load_dataset(city).queries[2].path)
    for method in ("netvlad", "learned"):
        assert cli(["query", str(index_copy), q, "--method", method, "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["matches"][0]["id"] == 2
    assert cli(["images", "rm", str(index_copy), "39"]) == 0  # a change to fold
    assert cli(["compact", str(index_copy)]) == 0
    new = json.loads((store.current_version(index_copy) / "manifest.json").read_text())
    assert (
        new["config"]["learned"] == conf["global"] and new["config"]["query"]["tiebreak"]["candidates"] == 4
    )
    assert new["learned_from"] == m["netvlad_from"] and "global" not in new["config"]


def test_a_moved_dataset_is_said_at_load_and_removed_additions_leave_no_bytes(
    tmp_path, city, vpr_log, monkeypatch
):
    import shutil

    from tests.helpers import query_paths
    from vpr.cli import main as cli
    from vpr.index import Index

    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted((city / "images" / "test" / "database").glob("*.jpg"))[:10]:
        shutil.copy(p, photos / p.name)
    idx = tmp_path / "idx"
    assert cli(["index", str(photos), "--out", str(idx), "--no-cnn", "--preset", "small"]) == 0
    assert cli(["images", "add", str(idx), str(query_paths(city)[0]), "--lat", "55.7", "--lon", "13.19"]) == 0
    assert cli(["images", "rm", str(idx), "10"]) == 0
    assert (idx / "live" / "images" / "10.jpg").is_file()
    assert cli(["compact", str(idx)]) == 0
    assert not (idx / "live" / "images" / "10.jpg").exists()  # its bytes went with it
    assert all(p.is_file() for p in photos.glob("*.jpg"))  # a removed version image's file is the user's
    photos.rename(tmp_path / "elsewhere")
    from vpr.log import logger

    monkeypatch.setattr(logger, "propagate", True)  # the cli() calls above turned it off
    vpr_log.clear()
    with Index.load(idx) as index:
        assert index.missing_files()[:2] == (10, 10)
    assert (
        "10 of 10 image files checked are missing" in vpr_log.text
        and "was the dataset moved?" in vpr_log.text
    )


def test_a_compaction_links_the_models_of_the_version_it_replaces(index_copy, city):
    """The models a compacted version holds are the ones of the version before: hard links (no 17 MB
    written again per compaction), which pruning the old version leaves in place; a model from outside the
    index is copied (its owner may change it)."""
    from vpr.cli import main as cli
    from vpr.index import Index
    from vpr.index.compact import main as compact

    with Index.load(index_copy) as index:
        assert index.remove(3)
    new = compact(index_copy)
    for rel in ("netvlad/model.onnx", "xfeat/model.onnx"):
        old, now = index_copy / "v0001" / rel, new / rel
        assert now.stat().st_ino == old.stat().st_ino and now.stat().st_nlink == 2, rel
    assert cli(["versions", str(index_copy), "--prune", "0"]) == 0
    with Index.load(index_copy) as index:  # verified against its checksums: whole
        assert index.version == "v0002" and index.get(3) is None and len(index) == 39
    assert (new / "netvlad/model.onnx").stat().st_nlink == 1
    assert (index_copy / "v0001" / "netvlad").exists() is False
