"""`vpr compact`: fold the additions and removals made through the service into a new version."""

from __future__ import annotations

from pathlib import Path

from .args import accept_missing_mark, accept_missing_mark_option
from .commands import summary


def register(sub) -> None:
    p = sub.add_parser(
        "compact",
        help=summary("compact"),
        description="Write a new version holding the index's images after the additions and "
        "removals made through the service, keeping image ids, and empty the log.",
    )
    p.add_argument("index", help="index directory")
    accept_missing_mark_option(p)
    p.set_defaults(func=run)


def run(args) -> None:
    from ..index import compact

    accept_missing_mark(args)
    print(f"current version: {compact.main(Path(args.index))}")
