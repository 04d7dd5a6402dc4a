"""`vpr eval`: recall@N, PR and latency of a query set against an index."""

from __future__ import annotations

from pathlib import Path

from ..kinds import KINDS
from ..metrics import RECALL_VALUES
from .args import (
    add_dataset_args,
    add_radius_arg,
    add_verify_args,
    load_dataset_arg,
    positive_int,
    query_options,
    recall_list,
)
from .commands import summary


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help=summary("eval"),
        description="Evaluate a query set (any dataset the readers accept: its queries, or all its "
        "images when it has no query split) against an index, per method and stage.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("queries", help="query dataset (folder or file)")
    p.add_argument("--out", required=True, help="output folder for the report")
    p.add_argument(
        "--methods",
        help=f"comma-separated methods: {', '.join(('bovw', *KINDS, 'fused'))} (default: all the index "
        "supports; netvlad is accepted for learned)",
    )
    recall = ",".join(map(str, RECALL_VALUES))
    p.add_argument(
        "--recall",
        type=recall_list,
        default=tuple(RECALL_VALUES),
        help=f"comma-separated N of recall@N (default {recall})",
    )
    add_radius_arg(p)
    add_verify_args(p)
    p.add_argument("--limit", type=positive_int, help="evaluate only the first N queries")
    p.add_argument(
        "--sequence",
        type=positive_int,
        metavar="L",
        help="also rank each query with the L-1 frames before it in its traverse (stage `sequence`)",
    )
    p.add_argument(
        "--allow-overlap",
        action="store_true",
        help="score queries that are database images or training images too (refused by default: they "
        "find themselves)",
    )
    p.add_argument(
        "--poses",
        metavar="MODEL",
        help="a COLMAP model holding the queries' true poses (matched by name; `vpr synth --sfm` writes "
        "OUT/sparse_queries): pose queries against the index's model (built with --sfm) are scored too: "
        "median position and rotation errors, the fractions under (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg)",
    )
    add_dataset_args(p)
    p.set_defaults(func=run)


def run(args) -> None:
    from .. import evaluation
    from ..report import markdown_table

    options = evaluation.EvalOptions(
        methods=tuple(m.strip() for m in args.methods.split(",") if m.strip()) if args.methods else None,
        recall_values=args.recall,
        radius_m=args.radius_m,
        shortlist=args.shortlist,
        rerank=args.rerank,
        limit=args.limit,
        query=query_options(args),
        allow_overlap=args.allow_overlap,
        sequence=args.sequence,
        poses=Path(args.poses) if args.poses else None,
    )
    report = evaluation.main(Path(args.index), load_dataset_arg(args.queries, args), Path(args.out), options)
    print(markdown_table(report))
    print(f"wrote results.json, results.md, recall.png, pr.png, per_query.csv, failures/ to {args.out}")
