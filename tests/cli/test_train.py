"""vpr.cli.train: `vpr export` errors."""

from vpr.cli import main as cli


def test_export_errors(tmp_path, capsys):
    assert cli(["export", str(tmp_path), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "not a training run" in capsys.readouterr().err
    assert cli(["export", "--init-only", "--out", str(tmp_path / "m.onnx")]) == 2
    assert "--init-only needs --db" in capsys.readouterr().err
