"""`vpr` command line: one module per command (`register(sub)` adds its parser, its function runs it),
a thin layer over the stage functions; every default is read from the component that owns it."""

from __future__ import annotations

import os

# The `vpr` command is vpr's own process (a library call leaves its host's environment alone): thread
# pools that busy-wait after their work steal the two cores from the next stage of a query (numpy's
# OpenBLAS after a matching product slowed the XFeat that followed from 23 to 44 ms, README "Benchmarks"):
# they sleep at once instead. Read when numpy and faiss load, so set before them; a caller's own value wins.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import importlib
import sys

from .. import __version__
from .commands import COMMANDS


class Parser(argparse.ArgumentParser):
    """A mistake on the command line is one line and where to look, not the usage block before it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\nsee `{self.prog} --help`\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with argv, only the command it names is registered in full (its module imported),
    the others by name and summary, so `vpr --help` and each command's start load no more than needed."""
    parser = Parser(
        prog="vpr",
        description="Visual place recognition: index a geotagged image "
        "database, find where a photo was taken, evaluate recall@N.",
    )
    parser.add_argument("--version", action="version", version=f"vpr {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    named = next((a for a in argv if not a.startswith("-")), None) if argv is not None else None
    wanted = [m for c, (m, _) in COMMANDS.items() if argv is None or c == named]
    for module in dict.fromkeys(wanted):
        importlib.import_module(f"{__name__}.{module}").register(sub)
    for command, (_, text) in COMMANDS.items():
        if command not in sub.choices:
            sub.add_parser(command, help=text)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    from ..errors import VprError
    from ..log import setup_logging

    setup_logging(args.verbose)
    try:
        args.func(args)
    except VprError as exc:
        print(f"vpr: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file system refusal the command did not foresee: still one line
        print(f"vpr: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vpr: interrupted", file=sys.stderr)
        return 130
    return 0
