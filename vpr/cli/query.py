"""`vpr query`: the places that match a photo (or each photo of a folder), and where it was taken."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

from tqdm import tqdm

from ..errors import ConfigError, VprError
from ..log import logger, visible
from ..search import PRIOR_RADIUS_M
from .args import add_verify_args, latitude, longitude, positive_float, positive_int, query_options
from .commands import summary
from .frames import answer_sequence, check_args, is_video
from .outputs import same_file, write_outputs


def register(sub) -> None:
    from ..retrieval import TOP_K
    from ..shortlist import METHOD_ALIASES, METHODS

    p = sub.add_parser(
        "query",
        help=summary("query"),
        description="Rank database images for a query photo and estimate its position. With a folder of "
        "photos, every one is queried: --csv writes the top-k of each, --pairs an image-pairs file for "
        "structure from motion (hloc's pairs_from_retrieval format: `query database` per line), --geojson "
        "the estimated positions. An index without positions still answers the similar images. With "
        "--sequence L, or a video file, the frames are matched as a sequence: each frame together with the "
        "L-1 before it (subfolders are separate traverses, frames ordered by the number their names end "
        "with, else by name), answered frame by frame with the sequence score.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument(
        "image",
        help="query image file, a folder of them, a manifest (.csv: its query rows), or a video (matched as a sequence)",
    )
    p.add_argument(
        "--method",
        default="fused",
        choices=(*METHODS, *METHOD_ALIASES),
        help="retrieval method (default fused; netvlad is the old name of learned)",
    )
    p.add_argument("--top-k", type=positive_int, default=TOP_K, help=f"matches per query (default {TOP_K})")
    add_verify_args(p)
    p.add_argument("--lat", type=latitude, help="position prior: latitude")
    p.add_argument("--lon", type=longitude, help="position prior: longitude")
    p.add_argument(
        "--radius-m",
        type=positive_float,
        default=PRIOR_RADIUS_M,
        help=f"position prior radius (default {PRIOR_RADIUS_M:g} m)",
    )
    p.add_argument(
        "--sequence",
        type=positive_int,
        metavar="L",
        help="match a folder of ordered frames (or a video) as a sequence of L frames (a video: 10)",
    )
    p.add_argument("--stride", type=positive_int, default=1, help="with a sequence: use every N-th frame")
    p.add_argument("--show", metavar="OUT.png", help="draw the query, top matches and inlier lines")
    p.add_argument("--json", action="store_true", help="print one JSON object (one per line for a folder)")
    p.add_argument("--inliers", action="store_true", help="with --json: include the inlier correspondences")
    p.add_argument(
        "--pose",
        action="store_true",
        help="the camera's 6-DoF pose in the model's frame too (an index built with --sfm): rotation "
        "(quaternion, world to camera), centre, PnP inliers, and the intrinsics used (EXIF focal length, "
        "else estimated from a prior)",
    )
    p.add_argument("--csv", metavar="OUT.csv", help="write query, rank, id, name, score, inliers, lat, lon")
    p.add_argument(
        "--pairs",
        metavar="OUT.txt",
        help="write `query database` image pairs, top-k per query without self-pairs, for hloc's "
        "match_features or COLMAP's matcher; names relative to --image-root",
    )
    p.add_argument(
        "--image-root",
        metavar="DIR",
        help="the folder both sides of --pairs are named relative to (default: the deepest folder that "
        "holds every query and every paired database image; said in the log)",
    )
    p.add_argument("--geojson", metavar="OUT.geojson", help="write the position estimates as GeoJSON points")
    p.set_defaults(func=run)


def run(args) -> None:
    from ..datasets.exif import list_images
    from ..index import Index
    from ..retrieval import Retriever

    if (args.lat is None) != (args.lon is None):
        raise ConfigError("a position prior needs both --lat and --lon")
    source = Path(args.image)
    if not source.exists():
        raise VprError(f"{source}: no such file or folder")
    if args.image_root and not args.pairs:
        raise ConfigError("--image-root names the folder of --pairs: give --pairs too")
    if args.sequence or is_video(source):
        if args.pose:
            raise ConfigError("--pose answers photos, not a --sequence or a video")
        _query_sequence(args, source)
        return
    if args.stride != 1:
        raise ConfigError("--stride picks frames of a sequence: give --sequence L or a video")
    manifest = source.is_file() and source.suffix.lower() == ".csv"
    many = source.is_dir() or manifest
    paths = _manifest_queries(source) if manifest else list_images(source) if many else [source]
    if source.is_dir():
        from ..datasets.exif import warn_unsupported

        warn_unsupported(source)
    if many and not paths:
        raise VprError(f"{source}: no images found in the folder")
    if args.show:
        if many:
            raise ConfigError("--show draws one query: give an image file, not a folder")
        from ..visualize import check_drawing_path

        check_drawing_path(Path(args.show))
    _check_output_folders(args)
    index = Index.load(args.index)
    if args.pose and index.scene is None:
        raise ConfigError(
            f"--pose: {args.index} was built without --sfm, so it has no 3D model to compute a pose against"
        )
    retriever = Retriever(index, query_options(args))
    root = source.parent if manifest or not many else source
    answers: list[tuple] = []
    try:
        _answer(args, index, retriever, paths, root, many, answers)
    except KeyboardInterrupt:  # what was answered is written, and said
        if any((args.csv, args.pairs, args.geojson)):
            write_outputs(args, answers)
            logger.warning(
                "interrupted after %d of %d queries: wrote their answers", len(answers), len(paths)
            )
        raise
    write_outputs(args, answers)


def _query_sequence(args, source: Path) -> None:
    from ..index import Index
    from ..retrieval import Retriever

    check_args(args)
    if not (source.is_dir() or is_video(source)):
        raise ConfigError(f"{source}: --sequence needs a folder of frames or a video file")
    _check_output_folders(args)
    index = Index.load(args.index)
    write_outputs(args, answer_sequence(args, index, Retriever(index, query_options(args)), source))


def _manifest_queries(path: Path) -> list[Path]:
    """The query images of a manifest (`vpr dataset split` writes them; all its images when it has no
    query rows)."""
    from ..datasets import load_dataset

    ds = load_dataset(path, "csv")
    return [im.path for im in (ds.queries or ds.database)]


def _check_output_folders(args) -> None:
    for out in (args.csv, args.pairs, args.geojson):
        if out and not Path(out).parent.is_dir():
            raise VprError(f"{out}: the folder {Path(out).parent} does not exist")


def _answer(args, index, retriever, paths: list[Path], root: Path, many: bool, answers: list) -> None:
    """Appends (query name, answer dict, query path, paired database paths) per readable query to
    answers, printing each as it comes."""
    from ..images import read_image
    from ..serialize import result_to_dict

    prior = (args.lat, args.lon, args.radius_m) if args.lat is not None else None
    for path in tqdm(paths, desc="query", unit="img", disable=not many):
        try:
            img = read_image(path)
        except VprError as exc:
            if not many:
                raise
            logger.warning("skipped %s", exc)
            continue
        wants = bool(args.show) or args.inliers
        # with --pairs, one more than asked: the query's own image is not a pair
        k = args.top_k + 1 if args.pairs else args.top_k
        res = retriever.query(
            img,
            args.method,
            k,
            args.shortlist,
            args.rerank,
            prior=prior,
            return_inliers=wants,
            pose=args.pose,
            exif=path,  # read for its EXIF focal length (the header only) when --pose
        )
        pairs = []
        if args.pairs:  # the database side's files, the query's own left out
            found = [Path(r["path"]) for r in index.rows([m.pos for m in res.matches])]
            pairs = [p for p in found if not same_file(path, p)]
        res.matches = res.matches[: args.top_k]
        if args.show:
            _show(args, index, retriever, img, res)
        out = result_to_dict(res, index, with_inliers=args.inliers)
        name = path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)
        answers.append((name, out, path, pairs[: args.top_k]))
        if args.json:
            print(
                json.dumps({"query": name, **out}) if many else json.dumps({"query": name, **out}, indent=2)
            )
        elif many:
            best = out["matches"][0] if out["matches"] else None
            print(
                f"{name}: "
                + (
                    f"{visible(best['name'])} (id {best['id']}) score {best['score']:.4f}"
                    if best
                    else "no match"
                )
            )
        else:
            _print(args, res, out)


def _show(args, index, retriever, img, res) -> None:
    from ..visualize import draw_result

    draw_result(
        index,
        img,
        res,
        Path(args.show),
        retriever.index.extractor,
        query_latlon=_known_position(Path(args.image)),
        min_inliers=retriever.verify_conf.min_inliers,
        tiebreak=retriever.options.tiebreak,
    )
    logger.info("wrote %s", args.show)


def _print(args, res, out: dict) -> None:
    print(
        f"{len(res.matches)} matches for {args.image} ({res.num_keypoints} keypoints, method {args.method}):"
    )
    for rank, m in enumerate(out["matches"], 1):
        inl = "" if m["inliers"] is None else f"  inliers {m['inliers']:4d}"
        inl += f"  xfeat {m['xfeat_inliers']:4d}" if m.get("xfeat_inliers") is not None else ""
        pos = "" if m["lat"] is None else f"  ({m['lat']:.6f}, {m['lon']:.6f})"
        print(f"{rank:3d}. id {m['id']:<6d} {visible(m['name'])[:60]:60s} score {m['score']:.4f}{inl}{pos}")
    scores = [m["score"] for m in out["matches"]]
    if any(a < b for a, b in itertools.pairwise(scores)):
        print(
            "(re-ranked: geometric verification moved a candidate above better-scored ones; see inliers/xfeat)"
        )
    e = out["estimate"]
    if e:
        where = (
            f"{e['lat']:.6f}, {e['lon']:.6f} +- {e['uncertainty_m']:.0f} m (confidence {e['confidence']:.2f})"
        )
    else:
        where = f"none ({res.abstain_reason})"
    print(f"estimate: {where}")
    if args.pose:
        p = out["pose"]
        if p is None:
            print(f"pose: none ({res.pose_reason})")
        else:
            cam = p["camera"]
            print(
                "pose: centre ({}) qvec ({}) {} inliers of {} correspondences, {:.2f} px; focal {:.1f} px ({})".format(
                    ", ".join(f"{v:.4f}" for v in p["centre"]),
                    ", ".join(f"{v:.5f}" for v in p["qvec"]),
                    p["inliers"],
                    p["correspondences"],
                    p["reprojection_px"],
                    cam["params"][0],
                    cam["source"],
                )
            )
            if "position" in p:  # a geo-registered model
                g = p["position"]
                print(
                    f"pose position: {g['lat']:.6f}, {g['lon']:.6f} ({g['east_m']:.1f} m east, "
                    f"{g['north_m']:.1f} m north, {g['up_m']:.1f} m up of the model's origin)"
                )


def _known_position(path: Path) -> tuple[float, float] | None:
    """The query's own position when its file tells it (benchmark @UTM@ name or EXIF GPS), for --show."""
    from ..datasets.benchmark import parse_name
    from ..datasets.exif import read_exif_gps

    try:
        rec = parse_name(path) if path.name.startswith("@") else read_exif_gps(path)
    except (VprError, OSError, ValueError):
        return None
    return (rec.lat, rec.lon) if rec is not None and rec.lat is not None else None
