"""training.conf: options checked before any work."""

from vpr.cli import main as cli


def test_training_options_are_checked_before_any_work(city, tmp_path, capsys):
    run = tmp_path / "run"
    for opts, message in [
        ('{"epochs": 0}', "epochs must be an integer >= 1, got 0"),
        ('{"lr": "fast"}', "lr must be a number > 0, got 'fast'"),
        ('{"input_size": [10, 10]}', "input_size must be [width, height], integers >= 32"),
        ('{"neg_radius_m": 5}', "neg_radius_m must be larger than pos_radius_m"),
        ('{"epoch": 3}', "unknown training options ['epoch']"),
    ]:
        assert cli(["train", "--db", str(city), "--out", str(run), "--set", opts]) == 2
        assert message in capsys.readouterr().err, opts
    assert not run.exists()
