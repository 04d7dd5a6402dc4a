"""`vpr query`: the places that match a photo, and where it was taken."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import ConfigError, VprError
from ..log import logger
from ..search import PRIOR_RADIUS_M
from .args import add_verify_args, latitude, longitude, positive_float, positive_int, verify_options


def register(sub) -> None:
    from ..retrieval import METHODS, TOP_K

    p = sub.add_parser(
        "query",
        help="find the places that match a photo",
        description="Rank database images for a query photo and estimate its position.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("image", help="query image file")
    p.add_argument("--method", default="fused", choices=METHODS, help="retrieval method (default fused)")
    p.add_argument("--top-k", type=positive_int, default=TOP_K, help=f"matches to print (default {TOP_K})")
    add_verify_args(p)
    p.add_argument("--lat", type=latitude, help="position prior: latitude")
    p.add_argument("--lon", type=longitude, help="position prior: longitude")
    p.add_argument(
        "--radius-m",
        type=positive_float,
        default=PRIOR_RADIUS_M,
        help=f"position prior radius (default {PRIOR_RADIUS_M:g} m)",
    )
    p.add_argument("--show", metavar="OUT.png", help="draw the query, top matches and inlier lines")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--inliers", action="store_true", help="with --json: include the inlier correspondences")
    p.set_defaults(func=run)


def run(args) -> None:
    from ..images import read_image
    from ..index import Index
    from ..retrieval import Retriever
    from ..serialize import result_to_dict

    if (args.lat is None) != (args.lon is None):
        raise ConfigError("a position prior needs both --lat and --lon")
    index = Index.load(args.index)
    retriever = Retriever(index, verify_options(args))
    img = read_image(args.image)
    prior = (args.lat, args.lon, args.radius_m) if args.lat is not None else None
    res = retriever.query(
        img,
        args.method,
        args.top_k,
        args.shortlist,
        args.rerank,
        prior=prior,
        return_inliers=bool(args.show) or args.inliers,
    )
    if args.show:
        _show(args, index, retriever, img, res)
    out = result_to_dict(res, index, with_inliers=args.inliers)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print(args, res, out)


def _show(args, index, retriever, img, res) -> None:
    from ..images import as_gray
    from ..visualize import draw_result

    draw_result(
        index,
        args.image,
        as_gray(img),
        res,
        Path(args.show),
        retriever.index.extractor,
        query_latlon=_known_position(Path(args.image)),
        min_inliers=retriever.verify_conf.min_inliers,
    )
    logger.info("wrote %s", args.show)


def _print(args, res, out: dict) -> None:
    print(
        f"{len(res.matches)} matches for {args.image} ({res.num_keypoints} keypoints, method {args.method}):"
    )
    for rank, m in enumerate(out["matches"], 1):
        inl = "" if m["inliers"] is None else f"  inliers {m['inliers']:4d}"
        pos = "" if m["lat"] is None else f"  ({m['lat']:.6f}, {m['lon']:.6f})"
        print(f"{rank:3d}. #{m['id']:<6d} {m['name'][:60]:60s} score {m['score']:.4f}{inl}{pos}")
    e = out["estimate"]
    if e:
        where = (
            f"{e['lat']:.6f}, {e['lon']:.6f} +- {e['uncertainty_m']:.0f} m (confidence {e['confidence']:.2f})"
        )
    else:
        where = f"none ({res.abstain_reason})"
    print(f"estimate: {where}")


def _known_position(path: Path) -> tuple[float, float] | None:
    """The query's own position when its file tells it (benchmark @UTM@ name or EXIF GPS), for --show."""
    from ..datasets.benchmark import parse_name
    from ..datasets.exif import read_exif_gps

    try:
        rec = parse_name(path) if path.name.startswith("@") else read_exif_gps(path)
    except (VprError, OSError, ValueError):
        return None
    return (rec.lat, rec.lon) if rec is not None and rec.lat is not None else None
