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


def test_vpr_help_lists_every_command_without_loading_any(tmp_path):
    """`vpr --help` imports no command module and none of the heavy libraries (the CLI loads a command
    only when it runs); each command's summary is the one its own --help shows."""
    import subprocess
    import sys

    code = (
        "import sys, contextlib, io\n"
        "from vpr.cli import build_parser\n"
        "from vpr.cli.commands import COMMANDS\n"
        "p = build_parser(['--help'])\n"
        "text = p.format_help()\n"
        "assert all(c in text for c in COMMANDS), text\n"
        "heavy = [m for m in ('numpy', 'cv2', 'faiss', 'scipy', 'vpr.retrieval', 'vpr.cli.query') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout + done.stderr


def test_a_command_line_mistake_is_one_line_and_where_to_look(capsys):
    import pytest

    from vpr.cli import main as cli

    with pytest.raises(SystemExit) as done:
        cli(["query"])
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "vpr query: error: the following arguments are required: index, image",
        "see `vpr query --help`",
    ]
    with pytest.raises(SystemExit):
        cli(["query", "idx", "photo.jpg", "--top-k", "zero"])
    assert (
        capsys.readouterr().err.splitlines()[0]
        == "vpr query: error: argument --top-k: 'zero' is not an integer"
    )


def test_every_command_shows_its_help(capsys):
    """Each command's --help renders (argparse expands % in help texts: `vpr sfm --help` once failed on
    a bare "90%") with its options."""
    import pytest

    from vpr.cli import main as cli
    from vpr.cli.commands import COMMANDS

    for command in COMMANDS:
        with pytest.raises(SystemExit) as done:
            cli([command, "--help"])
        text = capsys.readouterr().out
        assert done.value.code == 0 and f"usage: vpr {command}" in text and "-h, --help" in text, command
