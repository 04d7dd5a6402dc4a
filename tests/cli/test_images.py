"""vpr.cli.images: add, remove, list and export images of an index, list and prune its versions."""

import cv2
import numpy as np

from tests.helpers import query_paths
from vpr.cli import main as cli
from vpr.index import Index


def test_images_added_and_removed_from_the_command_line_are_in_the_index(index_copy, city, tmp_path, capsys):
    photo = tmp_path / "new.jpg"
    cv2.imwrite(str(photo), cv2.flip(cv2.imread(str(query_paths(city)[3])), 1))
    assert (
        cli(["images", "add", str(index_copy), str(tmp_path / "nope.jpg"), "--lat", "1", "--lon", "2"]) == 2
    )
    assert "nope.jpg: no such file or folder; nothing was added" in capsys.readouterr().err
    assert cli(["images", "add", str(index_copy), str(photo)]) == 2  # no EXIF GPS and no position given
    assert "no EXIF GPS position; give --lat and --lon" in capsys.readouterr().err
    assert cli(["images", "add", str(index_copy), str(photo), "--lat", "55.8", "--lon", "13.3"]) == 0
    assert "as #40" in capsys.readouterr().out
    assert cli(["images", "rm", str(index_copy), "2", "999"]) == 2
    assert "no image with id 999; nothing removed" in capsys.readouterr().err
    assert cli(["images", "rm", str(index_copy), "2"]) == 0
    assert capsys.readouterr().out == "removed #2\n"
    with Index.load(index_copy) as index:
        assert index.get(40)["name"] == "new.jpg" and index.get(2) is None and len(index) == 40
    assert cli(["images", "list", str(index_copy), "--limit", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and lines[2].startswith("#3 ")  # 2 is gone
    out = tmp_path / "d.npz"
    assert cli(["images", "export", str(index_copy), "--out", str(out)]) == 0
    with np.load(out) as z:
        assert z["vectors"].shape == (40, 1920) and 40 in z["ids"] and 2 not in z["ids"]


def test_versions_are_listed_and_pruned_but_never_the_current_one(index_copy, capsys):
    assert cli(["images", "rm", str(index_copy), "0"]) == 0
    assert cli(["compact", str(index_copy)]) == 0
    capsys.readouterr()
    assert cli(["versions", str(index_copy)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("  v0001") and lines[1].startswith("* v0002") and "39 images" in lines[1]
    assert cli(["versions", str(index_copy), "--prune", "0"]) == 0
    out = capsys.readouterr().out
    assert "deleted v0001" in out and not (index_copy / "v0001").exists()
    assert Index.load(index_copy).version == "v0002"


def test_names_with_control_or_bidi_characters_are_shown_visibly(index_copy, city, tmp_path, capsys):
    from vpr.log import visible

    assert visible("\u202egpj.exe") == "<U+202E>gpj.exe" and visible("a\nb\x1b[2J") == "a<U+000A>b<U+001B>[2J"
    assert visible("Zürich_日本.jpg") == "Zürich_日本.jpg"  # ordinary letters of any script stay
    photo = tmp_path / "\u202egpj.exe"
    photo.write_bytes(query_paths(city)[3].read_bytes())
    assert cli(["images", "add", str(index_copy), str(photo), "--lat", "55.8", "--lon", "13.3"]) == 0
    capsys.readouterr()
    assert cli(["images", "list", str(index_copy)]) == 0
    out = capsys.readouterr().out
    assert "<U+202E>gpj.exe" in out and "\u202e" not in out


def test_adding_a_folder_to_an_index_without_positions_and_the_same_bytes_twice(tmp_path, city, capsys):
    """A retrieval-only index grows without positions; a folder adds its images; bytes the index already
    holds are added again with a warning."""
    import shutil

    plain = tmp_path / "plain"
    plain.mkdir()
    db = sorted((city / "images" / "test" / "database").glob("*.jpg"))
    for i, p in enumerate(db[:10]):
        shutil.copy(p, plain / f"img{i:02d}.jpg")
    idx = tmp_path / "idx"
    assert cli(["index", str(plain), "--out", str(idx), "--no-cnn", "--preset", "small"]) == 0
    more = tmp_path / "more"
    more.mkdir()
    shutil.copy(db[12], more / "a.jpg")
    shutil.copy(plain / "img03.jpg", more / "b.jpg")  # the same bytes as image 3
    (more / "notes.txt").write_text("not an image")
    capsys.readouterr()
    assert cli(["images", "add", str(idx), str(more)]) == 0
    out, err = capsys.readouterr()
    assert (
        out.count("added ") == 2
        and "b.jpg: the index already holds these bytes (id 3); adding them again" in err
    )
    with Index.load(idx) as index:
        assert index.get(10)["lat"] is None and index.get(11)["name"] == "b.jpg"
    (tmp_path / "empty").mkdir()
    assert cli(["images", "add", str(idx), str(tmp_path / "empty")]) == 2
    assert "a folder with no images in it; nothing was added" in capsys.readouterr().err
