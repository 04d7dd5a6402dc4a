"""vpr.cli.args: value types that fail with one line."""

import pytest

from vpr.cli import main as cli


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "IDX", "CITY", "--out", "o", "--radius-m", "-5"], "argument --radius-m: -5.0 must be > 0"),
        (["eval", "IDX", "CITY", "--out", "o", "--recall", "0,5"], "argument --recall: 0 must be >= 1"),
        (
            ["eval", "IDX", "CITY", "--out", "o", "--recall", "1,x"],
            "argument --recall: 'x' is not an integer",
        ),
        (["query", "IDX", "q.jpg", "--lat", "95", "--lon", "3"], "argument --lat: 95.0 must be <= 90"),
        (["query", "IDX", "q.jpg", "--radius-m", "nan"], "argument --radius-m: 'nan' is not a finite number"),
        (["serve", "IDX", "--port", "99999"], "argument --port: 99999 must be <= 65535"),
    ],
)
def test_bad_numbers_on_the_command_line(city_index, city, argv, message, capsys):
    argv = [str(city_index) if a == "IDX" else str(city) if a == "CITY" else a for a in argv]
    with pytest.raises(SystemExit) as exit_:
        cli(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err
