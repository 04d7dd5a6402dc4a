"""What the commands share: argparse value types that fail with one line, the dataset and verification
options, JSON options, and the optional training modules."""

from __future__ import annotations

import argparse
import json
import math

from ..errors import VprError


def bounded(cast, lo: float | None = None, hi: float | None = None, open_lo: bool = False):
    """argparse type: cast(text), finite, within [lo, hi] (lo itself excluded with open_lo)."""

    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if cast is int else 'a number'}"
            ) from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if lo is not None and (value <= lo if open_lo else value < lo):
            raise argparse.ArgumentTypeError(f"{value} must be {'>' if open_lo else '>='} {lo}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"{value} must be <= {hi}")
        return value

    return parse


positive_int = bounded(int, 1)
positive_float = bounded(float, 0, open_lo=True)
latitude, longitude = bounded(float, -90, 90), bounded(float, -180, 180)


def recall_list(text: str) -> tuple[int, ...]:
    """argparse type: comma-separated N >= 1 of recall@N, sorted, duplicates dropped."""
    return tuple(sorted({positive_int(n.strip()) for n in text.split(",") if n.strip()})) or (1,)


def json_option(text: str | None, flag: str) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise VprError(f"{flag}: not valid JSON ({exc})") from None
    except RecursionError:
        raise VprError(f"{flag}: nested too deeply") from None
    if not isinstance(value, dict):
        raise VprError(f"{flag}: expected a JSON object, e.g. '{{\"epochs\": 4}}'")
    return value


def dataset_options(args) -> dict:
    return {
        "split": getattr(args, "split", None),
        "place_tolerance": getattr(args, "place_tolerance", None),
        "images_root": getattr(args, "images_root", None),
        "utm_zone": getattr(args, "utm_zone", None),
        "db_dir": getattr(args, "db_dir", None),
        "query_dir": getattr(args, "query_dir", None),
    }


def load_dataset_arg(path, args):
    from ..datasets import load_dataset

    return load_dataset(path, args.format, **dataset_options(args))


def add_dataset_args(p) -> None:
    from ..datasets import FORMATS

    p.add_argument("--format", choices=FORMATS, help="dataset format (default: detected)")
    p.add_argument("--split", help="benchmark split to read (test, val, train; default: first present)")
    p.add_argument(
        "--place-tolerance", type=bounded(int, 0), help="place-labelled sets: numeric labels within +-N match"
    )
    p.add_argument("--images-root", help=".mat files: folder the image paths are relative to")
    p.add_argument("--utm-zone", help=".mat files: UTM zone of the positions, e.g. 17T")
    p.add_argument("--db-dir", help="place-labelled folder pairs: database sub-folder")
    p.add_argument("--query-dir", help="place-labelled folder pairs: query sub-folder")


def add_verify_args(p) -> None:
    """Shortlist, re-ranking and query options, shared by `query` and `eval`."""
    from ..retrieval import SHORTLIST

    p.add_argument(
        "--shortlist",
        type=positive_int,
        default=SHORTLIST,
        help=f"candidates to verify (default {SHORTLIST})",
    )
    p.add_argument(
        "--rerank",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="re-rank the shortlist by RANSAC inliers (default on)",
    )
    p.add_argument(
        "--verify-mode",
        choices=("auto", "words", "descriptors"),
        help="tentative matches from shared visual words (fast) or descriptor matching; auto (default): "
        "descriptors when the index's vocabulary is too small for words",
    )
    p.add_argument(
        "--model",
        choices=("homography", "fundamental"),
        help="geometric model fitted by RANSAC (default homography)",
    )
    p.add_argument(
        "--set",
        metavar="JSON",
        help='query options over the index\'s recorded ones (vpr.options), e.g. \'{"query": {"tiebreak": '
        '{"margin_sigma": 2}, "fusion": {"weights": {"bovw": 0.2}}}}\'',
    )


def set_query_options(text: str | None) -> dict:
    """The query options' overrides of a --set JSON text (`{"query": {...}}`)."""
    given = json_option(text, "--set")
    unknown = set(given) - {"query"}
    if unknown:
        raise VprError(f'--set: query options go under "query", got {sorted(unknown)}')
    out = dict(given.get("query") or {})
    if not isinstance(out, dict):
        raise VprError('--set: "query" must be an object')
    return out


def query_options(args) -> dict:
    """The query options' overrides that --set and the verification flags make."""
    out = set_query_options(args.set)
    flags = {k: v for k, v in (("mode", args.verify_mode), ("model", args.model)) if v is not None}
    if flags:
        out["verification"] = {**out.get("verification", {}), **flags}
    return out


def training_module(name: str):
    """training.<name>, or a clear error when the train extra (torch) is not installed."""
    import importlib

    try:
        return importlib.import_module(f"training.{name}")
    except ImportError as exc:
        raise VprError(
            f"`vpr {name}` needs the train extra: pip install torch==2.13.0 && pip install -e '.[train]' ({exc})"
        ) from None


def add_radius_arg(p) -> None:
    """--radius-m: how far from a query a database image still shows its place (the ground truth)."""
    from ..datasets import DEFAULT_RADIUS_M

    p.add_argument(
        "--radius-m",
        type=positive_float,
        default=DEFAULT_RADIUS_M,
        help=f"positive radius in metres (default {DEFAULT_RADIUS_M:g})",
    )


def accept_missing_mark_option(p) -> None:
    """--accept-missing-mark: load a live log whose completeness mark (live/wal.mark) is gone."""
    p.add_argument(
        "--accept-missing-mark",
        action="store_true",
        help="load the live log although its completeness mark (live/wal.mark) is missing: changes cut "
        "from its end would go unnoticed (VPR_ACCEPT_MISSING_MARK=1 for any command)",
    )


def accept_missing_mark(args) -> None:
    """The option, for every load in this process (vpr.index.wal reads it)."""
    import os

    from ..index.wal import ACCEPT_MISSING_MARK

    if getattr(args, "accept_missing_mark", False):
        os.environ[ACCEPT_MISSING_MARK] = "1"
