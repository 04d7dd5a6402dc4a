"""vpr.cli.dataset: `vpr dataset info`."""

import json

import pytest

from vpr.cli import main as cli


def test_dataset_info_cli(tmp_path, capsys, city):
    assert cli(["dataset", "info", str(city), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "benchmark" and info["database_images"] == 40 and info["queries"] == 40
    assert info["queries_with_positive"] == 40 and info["bbox"][0] == pytest.approx(55.7047, abs=0.01)
    assert cli(["dataset", "info", str(tmp_path / "missing")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
