"""`vpr` command line: one module per command (`register(sub)` adds its parser, its function runs it),
a thin layer over the stage functions; every default is read from the component that owns it."""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..errors import VprError
from ..log import setup_logging
from . import compact, dataset, evaluate, images, index, query, serve, synth, train

COMMANDS = (synth, dataset, index, query, evaluate, train, serve, compact, images)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vpr",
        description="Visual place recognition: index a geotagged image "
        "database, find where a photo was taken, evaluate recall@N.",
    )
    parser.add_argument("--version", action="version", version=f"vpr {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
