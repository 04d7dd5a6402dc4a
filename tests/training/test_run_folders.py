"""Damaged training run folders give one line naming the file and the field; a run is resumed only on the
images it was trained on."""

import json
import shutil

import pytest

from vpr.cli import main as cli
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main

pytest.importorskip("torch", reason="the train extra (torch) is not installed")


def _damage(run, name, how):
    path = run / name
    if how == "missing":
        path.unlink()
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "not json":
        path.write_text("{epoch: 2")
    elif how == "a list":
        path.write_text("[]")
    else:  # drop a field
        data = json.loads(path.read_text())
        del data[how]
        path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "name, how, message",
    [
        ("run.json", "missing", "no run.json"),
        ("run.json", "not json", "unreadable"),
        ("run.json", "a list", "must be a JSON object"),
        ("run.json", "conf", "no field 'conf'"),
        ("run.json", "database", "no field 'database'"),
        ("state.json", "missing", "missing"),
        ("state.json", "empty", "unreadable"),
        ("state.json", "untrained", "no field 'untrained'"),
        ("state.json", "best", "no field 'best'"),
        ("best.safetensors", "missing", "no best.safetensors"),
        ("best.safetensors", "empty", "not a checkpoint of this model"),
    ],
)
def test_a_damaged_run_folder_is_one_line_naming_the_file(
    trained_model, tmp_path, capsys, name, how, message
):
    run = tmp_path / "run"
    shutil.copytree(trained_model[0], run)
    path = _damage(run, name, how)
    assert cli(["export", str(run), "--out", str(tmp_path / "m.onnx"), "--force"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path if path.exists() else run) in err[0] and message in err[0], err
    assert not (tmp_path / "m.onnx").exists()


def test_resuming_a_run_on_another_dataset_is_refused(trained_model, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_model[0], run)
    other = synth_main(SynthConfig(places=12, seed=5), tmp_path / "city2")
    before = (run / "state.json").read_text()
    assert cli(["train", "--db", str(other), "--out", str(run)]) != 0
    err = capsys.readouterr().err.strip()
    assert "this run was trained on" in err and "is another set" in err and "give a new --out" in err
    assert (run / "state.json").read_text() == before  # nothing of the run was touched
    assert len(json.loads((run / "run.json").read_text())["trained_on"]) == 80
