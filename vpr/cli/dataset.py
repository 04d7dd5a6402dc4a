"""`vpr dataset info`: what a dataset is, as the readers see it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import VprError
from .args import add_dataset_args, add_radius_arg, bounded, load_dataset_arg, positive_int
from .commands import summary

FORMATS_HELP = """dataset formats (detected; --format overrides):
  exif        a folder of photos with EXIF GPS (none with GPS: read without positions, retrieval only)
  csv         a manifest with a header row, paths relative to the manifest's folder:
                path,lat,lon[,heading,timestamp]            WGS84 degrees
                path,utm_east,utm_north,utm_zone            UTM metres, zone like 33U
                path,place                                  a place label, no positions
              optional column role: database (default) or query
  benchmark   @UTM_east@UTM_north@zone@letter@lat@lon@...@.jpg files, or a benchmark root
              images/{train,val,test}/{database,queries} (--split)
  mat         Pittsburgh / Tokyo 24/7 dbStruct .mat (--images-root, --utm-zone)
  msls        a Mapillary SLS city folder
  places      folder pairs such as database/queries, ref/query, summer/winter (--db-dir, --query-dir):
              alike file names label places (--place-tolerance N), others are read without labels"""


def register(sub) -> None:
    p = sub.add_parser(
        "dataset",
        help=summary("dataset"),
        description="Inspect a geotagged image dataset, or hold queries out of one.",
        epilog=FORMATS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="SUBCOMMAND")
    p = dsub.add_parser(
        "info",
        help="format, counts, bounding box, queries with positives",
        description="Detected format, numbers of database images and queries, bounding box, "
        "and how many queries have at least one positive.",
    )
    p.add_argument("path", help="dataset folder or file")
    add_radius_arg(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    add_dataset_args(p)
    p.set_defaults(func=info)
    p = dsub.add_parser(
        "split",
        help="hold every N-th image out as a query (a manifest for `vpr index` and `vpr eval`)",
        description="Write a CSV manifest in which every N-th database image is a query and the others "
        "the database, so that `vpr index MANIFEST` indexes the database and `vpr eval INDEX MANIFEST` "
        "scores queries the index does not hold (a query found as itself proves nothing).",
    )
    p.add_argument("path", help="dataset folder or file")
    p.add_argument("--every", type=positive_int, default=2, help="one query every N images (default 2)")
    p.add_argument("--offset", type=bounded(int, 0), default=1, help="index of the first query (default 1)")
    p.add_argument("--out", required=True, help="manifest to write (.csv)")
    add_dataset_args(p)
    p.set_defaults(func=split)


def info(args) -> None:
    from ..datasets import ground_truth

    ds = load_dataset_arg(args.path, args)
    out = {
        "path": str(args.path),
        "format": ds.format,
        "name": ds.name,
        "database_images": len(ds.database),
        "queries": len(ds.queries),
        "skipped": ds.skipped,
        "bbox": ds.bbox(),
        "order": _order(ds),
    }
    if ds.queries:
        try:
            gt = ground_truth(ds, args.radius_m)
            out["queries_with_positive"] = int(sum(len(g) > 0 for g in gt))
            by_radius = all(im.has_position for im in ds.queries)
            out["ground_truth"] = f"radius {args.radius_m:g} m" if by_radius else "place labels"
        except ValueError as exc:
            out["ground_truth"] = f"unavailable: {exc}"
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for k, v in out.items():
        if k == "bbox" and v:
            v = f"lat {v[0]:.6f}..{v[2]:.6f}, lon {v[1]:.6f}..{v[3]:.6f}"
        print(f"{k:>22}: {v}")


def split(args) -> None:
    from ..datasets import csv_manifest
    from ..datasets.base import hold_out

    ds = load_dataset_arg(args.path, args)
    if ds.queries:
        raise VprError(
            f"{args.path}: already has {len(ds.queries)} queries apart from its database; use it as it is"
        )
    held = hold_out(ds, args.every, args.offset)
    out = csv_manifest.write(held, Path(args.out))
    print(f"wrote {out}: {len(held.database)} database images, {len(held.queries)} queries")


def _order(ds) -> str:
    """How the images are ordered within their traverses (folders), for sequence matching."""
    from ..sequence import traverse_order

    parts = []
    for role, images in (("database", ds.database), ("queries", ds.queries)):
        if images:
            traverses = len({im.path.parent for im in images})
            parts.append(
                f"{role}: {traverses} traverse{'s' * (traverses > 1)} by {traverse_order(images)[1]}"
            )
    return "; ".join(parts)
