"""vpr.cli.index: `vpr index` options."""

import pytest

from vpr.cli import main as cli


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
        ('{"xfeat": {"max_upsample": 0.5}}', "xfeat.max_upsample must be a number >= 1, got 0.5"),
        ('{"bovw": 5}', "bovw must be an object, got 5"),
    ]:
        assert cli(["index", str(city), "--out", str(tmp_path / "i"), "--set", override]) == 2
        assert message in capsys.readouterr().err, override
    assert not (tmp_path / "i").exists()


@pytest.mark.parametrize(
    "options, message",
    [
        (["--milvus-uri", "m.db"], "--milvus-uri and --milvus-collection need --backend milvus"),
        (["--set", '{"backend": "qdrant"}'], "unknown search backend 'qdrant'; valid: {faiss,milvus}"),
        (["--address", "auto"], "--address needs --engine ray"),
        (["--no-cnn", "--netvlad", "m.onnx"], "--no-cnn and --model exclude each other"),
    ],
)
def test_options_that_do_not_go_together_are_refused_before_any_work(
    city, tmp_path, capsys, options, message
):
    assert cli(["index", str(city), "--out", str(tmp_path / "x"), *options]) == 2
    assert message in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_a_new_version_keeps_the_preset_of_the_index(city, tmp_path, capsys):
    import json

    out = tmp_path / "idx"
    small = city / "images" / "test" / "database"
    assert cli(["index", str(small), "--out", str(out), "--no-cnn", "--preset", "small"]) == 0
    capsys.readouterr()
    assert cli(["index", str(small), "--out", str(out), "--no-cnn", "--set", '{"seed": 1}']) == 0
    manifest = json.loads((out / "v0002" / "manifest.json").read_text())
    assert manifest["preset"] == "small" and manifest["config"]["bovw"]["words"] == 4096
    out_text, err = capsys.readouterr()
    assert "keeping the preset 'small'" in err and out_text.strip() == f"published {out / 'v0002'}"
    assert cli(["index", str(small), "--out", str(out), "--no-cnn", "--set", '{"seed": 1}']) == 0
    assert capsys.readouterr().out.strip() == f"up to date: {out / 'v0002'}"  # nothing published


def test_the_folder_pair_options_are_named_as_typed(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    assert cli(["dataset", "info", str(tmp_path), "--format", "places"]) == 2
    assert "or pass --db-dir and --query-dir)" in capsys.readouterr().err
