"""vpr.cli.dataset: `vpr dataset info`."""

import csv
import json
from pathlib import Path

import pytest

from vpr.cli import main as cli
from vpr.datasets import Dataset, csv_manifest, load_dataset


def test_dataset_info_cli(tmp_path, capsys, city):
    assert cli(["dataset", "info", str(city), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "benchmark" and info["database_images"] == 40 and info["queries"] == 40
    assert info["order"] == "database: 1 traverse by frame number; queries: 1 traverse by frame number"
    assert info["queries_with_positive"] == 40 and info["bbox"][0] == pytest.approx(55.7047, abs=0.01)
    assert cli(["dataset", "info", str(tmp_path / "missing")]) == 2
    assert "no such file or folder" in capsys.readouterr().err


def test_split_holds_every_second_image_out_and_eval_refuses_self_matches(city, city_index, tmp_path, capsys):
    manifest = tmp_path / "split.csv"
    assert cli(["dataset", "split", str(city), "--out", str(manifest)]) == 2  # the city has its queries
    assert "already has 40 queries" in capsys.readouterr().err
    ds = load_dataset(city)
    db_only = csv_manifest.write(Dataset("city", "csv", city, ds.database), tmp_path / "db.csv")
    assert cli(["dataset", "split", str(db_only), "--every", "2", "--out", str(manifest)]) == 0
    assert "20 database images, 20 queries" in capsys.readouterr().out
    back = list(csv.DictReader(manifest.open()))
    assert [r["role"] for r in back[:2]] == ["database", "database"] and back[20]["role"] == "query"
    queries = {r["path"] for r in back if r["role"] == "query"}
    assert not queries & {r["path"] for r in back if r["role"] == "database"}
    # the city index holds every database image: its queries would find themselves
    out = tmp_path / "eval"
    assert cli(["eval", str(city_index), str(manifest), "--out", str(out), "--methods", "vlad"]) == 2
    err = capsys.readouterr().err
    assert "20 of 20 queries are database images of the index" in err and "--allow-overlap" in err
    assert (
        cli(
            [
                "eval",
                str(city_index),
                str(manifest),
                "--out",
                str(out),
                "--methods",
                "vlad",
                "--allow-overlap",
            ]
        )
        == 0
    )
    report = json.loads((out / "results.json").read_text())
    assert report["queries_in_database"] == 20 and report["results"][0]["recall"]["1"] == 1.0
    # paths relative to the manifest (it moves with its images); `vpr query` takes it and asks its queries
    assert not Path(back[0]["path"]).is_absolute() and (manifest.parent / back[0]["path"]).is_file()
    capsys.readouterr()
    assert cli(["query", str(city_index), str(manifest), "--json", "--top-k", "1", "--no-rerank"]) == 0
    answers = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(answers) == 20 and all(a["query"] for a in answers)


def test_a_folder_holding_a_manifest_is_read_through_it(city, tmp_path, capsys):
    import shutil

    folder = tmp_path / "places"
    folder.mkdir()
    db = sorted((city / "images/test/database").glob("*.jpg"))[:4]
    for i, p in enumerate(db):
        shutil.copy(p, folder / f"{i}.jpg")
    (folder / "manifest.csv").write_text("path,place\n0.jpg,a\n1.jpg,a\n2.jpg,b\n3.jpg,b\n")
    assert cli(["dataset", "info", str(folder)]) == 0
    out, err = capsys.readouterr()
    assert "holds a manifest.csv: reading it" in err and "csv" in out


def test_a_renamed_copy_of_a_database_image_is_found_by_its_bytes(city, city_index, tmp_path, capsys):
    src = sorted((city / "images/test/database").glob("*.jpg"))[5]
    (tmp_path / "copy.jpg").write_bytes(src.read_bytes())
    (tmp_path / "m.csv").write_text(
        f"path,lat,lon,role\n{src},55.7,13.19,database\ncopy.jpg,55.7,13.19,query\n"
    )
    assert cli(["eval", str(city_index), str(tmp_path / "m.csv"), "--out", str(tmp_path / "e")]) == 2
    assert "1 of 1 queries are database images" in capsys.readouterr().err


def test_a_folder_without_images_says_so(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    assert cli(["dataset", "info", str(tmp_path)]) == 2
    assert "no images found (looked for .jpg" in capsys.readouterr().err
