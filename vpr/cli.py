"""`vpr` command line: a thin layer over the stage functions."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from . import __version__
from .errors import ConfigError, VprError
from .log import logger, setup_logging


def _synth(args) -> None:
    from .datasets.synth import SynthConfig, main

    cfg = SynthConfig(
        places=args.places,
        seed=args.seed,
        origin_lat=args.origin_lat,
        origin_lon=args.origin_lon,
        spacing_m=args.spacing_m,
        viewpoint=args.viewpoint,
        appearance=args.appearance,
    )
    out = main(cfg, Path(args.out), args.workers)
    print(f"wrote {args.places} places x 2 traverses to {out}/images/test/{{database,queries}}")


def _dataset_options(args) -> dict:
    return {
        "split": getattr(args, "split", None),
        "place_tolerance": getattr(args, "place_tolerance", None),
        "images_root": getattr(args, "images_root", None),
        "utm_zone": getattr(args, "utm_zone", None),
        "db_dir": getattr(args, "db_dir", None),
        "query_dir": getattr(args, "query_dir", None),
    }


def _load(path, args):
    from .datasets import load_dataset

    return load_dataset(path, args.format, **_dataset_options(args))


def _dataset_info(args) -> None:
    from .datasets import ground_truth

    ds = _load(args.path, args)
    info = {
        "path": str(args.path),
        "format": ds.format,
        "name": ds.name,
        "database_images": len(ds.database),
        "queries": len(ds.queries),
        "skipped": ds.skipped,
        "bbox": ds.bbox(),
    }
    if ds.queries:
        try:
            gt = ground_truth(ds, args.radius_m)
            info["queries_with_positive"] = int(sum(len(g) > 0 for g in gt))
            info["ground_truth"] = (
                "place labels"
                if not all(im.has_position for im in ds.queries)
                else f"radius {args.radius_m:g} m"
            )
        except ValueError as exc:
            info["ground_truth"] = f"unavailable: {exc}"
    if args.json:
        print(json.dumps(info, indent=2))
        return
    for k, v in info.items():
        if k == "bbox" and v:
            v = f"lat {v[0]:.6f}..{v[2]:.6f}, lon {v[1]:.6f}..{v[3]:.6f}"
        print(f"{k:>22}: {v}")


def _index(args) -> None:
    from . import config
    from .index import build

    overrides = _json_option(args.set, "--set") or {}
    if args.backend:
        overrides["backend"] = args.backend
    milvus = {k: v for k, v in (("uri", args.milvus_uri), ("collection", args.milvus_collection)) if v}
    if milvus:
        if (args.backend or overrides.get("backend")) != "milvus":
            raise ConfigError("--milvus-uri and --milvus-collection need --backend milvus")
        overrides["milvus"] = {**overrides.get("milvus", {}), **milvus}
    if args.address and args.engine != "ray":
        raise ConfigError("--address needs --engine ray")
    if args.no_cnn:
        if args.netvlad:
            raise ConfigError("--no-cnn and --netvlad exclude each other")
        overrides["global"] = {**overrides.get("global", {}), "enabled": False}
    conf = config.resolve(args.preset, overrides)
    ds = _load(args.dataset, args)
    version = build.main(
        conf,
        ds,
        Path(args.out),
        Path(args.vocabulary) if args.vocabulary else None,
        args.workers,
        Path(args.netvlad) if args.netvlad else None,
        engine=args.engine,
        address=args.address,
    )
    print(f"published {version}")


def _query(args) -> None:
    from .images import as_gray, read_image
    from .index import Index
    from .retrieval import Retriever
    from .serialize import result_to_dict

    if (args.lat is None) != (args.lon is None):
        raise ConfigError("a position prior needs both --lat and --lon")
    index = Index.load(args.index)
    retriever = Retriever(index, _verify_conf(args))
    gray = read_image(args.image)
    prior = (args.lat, args.lon, args.radius_m) if args.lat is not None else None
    res = retriever.query(
        gray,
        args.method,
        args.top_k,
        args.shortlist,
        args.rerank,
        prior=prior,
        return_inliers=bool(args.show) or args.inliers,
    )
    if args.show:
        from .visualize import draw_result

        draw_result(
            index,
            args.image,
            as_gray(gray),
            res,
            Path(args.show),
            retriever.index.extractor,
            query_latlon=_known_position(Path(args.image)),
            min_inliers=retriever.verify_conf.min_inliers,
        )
        logger.info("wrote %s", args.show)
    out = result_to_dict(res, index, with_inliers=args.inliers)
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(
        f"{len(res.matches)} matches for {args.image} ({res.num_keypoints} keypoints, method {args.method}):"
    )
    for rank, m in enumerate(out["matches"], 1):
        inl = "" if m["inliers"] is None else f"  inliers {m['inliers']:4d}"
        pos = "" if m["lat"] is None else f"  ({m['lat']:.6f}, {m['lon']:.6f})"
        print(f"{rank:3d}. #{m['id']:<6d} {m['name'][:60]:60s} score {m['score']:.4f}{inl}{pos}")
    e = out["estimate"]
    print(
        "estimate: "
        + (
            f"{e['lat']:.6f}, {e['lon']:.6f} +- {e['uncertainty_m']:.0f} m (confidence {e['confidence']:.2f})"
            if e
            else f"none ({res.abstain_reason})"
        )
    )


def _eval(args) -> None:
    from . import evaluate
    from .report import markdown_table

    ds = _load(args.queries, args)
    report = evaluate.main(
        Path(args.index),
        ds,
        Path(args.out),
        tuple(args.methods.split(",")) if args.methods else None,
        args.recall,
        args.radius_m,
        args.shortlist,
        args.rerank,
        args.limit,
        _verify_conf(args),
    )
    print(markdown_table(report))
    print(f"wrote results.json, results.md, recall.png, pr.png, per_query.csv, failures/ to {args.out}")


def _training_module(name: str):
    """training.<name>, or a clear error when the train extra (torch) is not installed."""
    import importlib

    try:
        return importlib.import_module(f"training.{name}")
    except ImportError as exc:
        raise VprError(
            f"`vpr {name}` needs the train extra: pip install torch==2.13.0 && pip install -e '.[train]' ({exc})"
        ) from None


def _json_option(text: str | None, flag: str) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise VprError(f"{flag}: not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise VprError(f"{flag}: expected a JSON object, e.g. '{{\"epochs\": 4}}'")
    return value


def _train(args) -> None:
    train = _training_module("train")
    conf = _json_option(args.set, "--set")
    if args.epochs is not None:
        conf["epochs"] = args.epochs
    train.validate(conf)  # before the dataset is read
    best = train.main(_load(args.db, args), Path(args.out), conf)
    print(f"best checkpoint: {best}")


def _export(args) -> None:
    export = _training_module("export")
    if args.init_only:
        if not args.db:
            raise VprError("--init-only needs --db DATASET (the database to initialise the centroids on)")
        out = export.main(Path(args.out), dataset=_load(args.db, args), pca_dim=args.pca_dim)
    else:
        if not args.run_dir or not (Path(args.run_dir) / "best.safetensors").is_file():
            raise VprError(
                f"{args.run_dir}: not a training run (no best.safetensors); train with `vpr train`"
            )
        out = export.main(Path(args.out), run_dir=Path(args.run_dir), pca_dim=args.pca_dim)
    print(f"wrote {out}")


def _serve(args) -> None:
    import uvicorn

    from service.config import Settings
    from service.main import create_app

    from .index import Index
    from .index.live import writer_lock

    overrides = {
        k: v
        for k, v in {
            "max_upload_bytes": args.max_upload_bytes,
            "max_pixels": args.max_pixels,
            "max_concurrency": args.max_concurrency,
            "max_queue": args.max_queue,
            "request_timeout_s": args.request_timeout_s,
        }.items()
        if v is not None
    }
    settings = Settings(index=str(args.index), **overrides)
    if not settings.api_token and args.host not in ("127.0.0.1", "localhost", "::1"):
        logger.warning(
            "additions and deletions are open to anyone who can reach %s; set VPR_API_TOKEN to require "
            "a token for them",
            args.host,
        )
    # lock and load here, once: a busy or broken index is a one-line error, not a uvicorn traceback
    with writer_lock(Path(args.index), "vpr serve"):
        index = Index.load(args.index)
        print(f"serving {args.index} on http://{args.host}:{args.port}/ (API docs at /docs)", flush=True)
        from service.protocol import with_header_timeout

        uvicorn.run(
            create_app(settings, index),
            host=args.host,
            port=args.port,
            log_level="info",
            http=with_header_timeout(settings.header_timeout_s),
        )


def _compact(args) -> None:
    from .index import compact

    print(f"current version: {compact.main(Path(args.index))}")


def _known_position(path: Path) -> tuple[float, float] | None:
    """The query's own position when its file tells it (benchmark @UTM@ name or EXIF GPS), for --show."""
    from .datasets.exif import read_exif_gps
    from .datasets.utm_names import parse_name

    try:
        rec = parse_name(path) if path.name.startswith("@") else read_exif_gps(path)
    except (VprError, OSError, ValueError):
        return None
    return (rec.lat, rec.lon) if rec is not None and rec.lat is not None else None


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


def _add_verify_args(p) -> None:
    """Shortlist and geometric re-ranking options, shared by `query` and `eval`."""
    p.add_argument("--shortlist", type=positive_int, default=50, help="candidates to verify (default 50)")
    p.add_argument(
        "--rerank",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="re-rank the shortlist by RANSAC inliers (default on)",
    )
    p.add_argument(
        "--verify-mode",
        default="auto",
        choices=("auto", "words", "descriptors"),
        help="tentative matches from shared visual words (fast) or descriptor matching; auto (default): "
        "descriptors when the index's vocabulary is too small for words",
    )
    p.add_argument(
        "--model",
        default="homography",
        choices=("homography", "fundamental"),
        help="geometric model fitted by RANSAC",
    )


def _verify_conf(args) -> dict:
    return {"mode": args.verify_mode, "model": args.model}


def _add_dataset_args(p) -> None:
    from .datasets import FORMATS

    p.add_argument("--format", choices=FORMATS, help="dataset format (default: detected)")
    p.add_argument("--split", help="benchmark split to read (test, val, train; default: first present)")
    p.add_argument(
        "--place-tolerance", type=bounded(int, 0), help="place-labelled sets: numeric labels within +-N match"
    )
    p.add_argument("--images-root", help=".mat files: folder the image paths are relative to")
    p.add_argument("--utm-zone", help=".mat files: UTM zone of the positions, e.g. 17T")
    p.add_argument("--db-dir", help="place-labelled folder pairs: database sub-folder")
    p.add_argument("--query-dir", help="place-labelled folder pairs: query sub-folder")


def build_parser() -> argparse.ArgumentParser:
    from .backends import BACKENDS
    from .config import PRESETS
    from .parallel import ENGINES
    from .retrieval import METHODS

    parser = argparse.ArgumentParser(
        prog="vpr",
        description="Visual place recognition: index a geotagged image "
        "database, find where a photo was taken, evaluate recall@N.",
    )
    parser.add_argument("--version", action="version", version=f"vpr {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "synth",
        help="render a synthetic geotagged city (database + query traverse)",
        description="Render a synthetic city in the benchmark @UTM@ naming, deterministic per seed.",
    )
    p.add_argument("out", help="output folder (a benchmark root)")
    p.add_argument(
        "--places", type=positive_int, default=50, help="number of places on the route (default 50)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--origin-lat", type=latitude, default=55.7047, help="latitude of the route start")
    p.add_argument("--origin-lon", type=longitude, default=13.1910, help="longitude of the route start")
    p.add_argument(
        "--spacing-m", type=positive_float, default=30.0, help="distance between places (default 30 m)"
    )
    p.add_argument(
        "--viewpoint", type=bounded(float, 0), default=1.0, help="scale of the query viewpoint change"
    )
    p.add_argument(
        "--appearance", type=bounded(float, 0), default=1.0, help="scale of the query appearance change"
    )
    p.add_argument("--workers", type=positive_int, help="processes (default: all cores)")
    p.set_defaults(func=_synth)

    p = sub.add_parser("dataset", help="inspect a dataset", description="Inspect a geotagged image dataset.")
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="SUBCOMMAND")
    p = dsub.add_parser(
        "info",
        help="format, counts, bounding box, queries with positives",
        description="Detected format, numbers of database images and queries, bounding box, "
        "and how many queries have at least one positive.",
    )
    p.add_argument("path", help="dataset folder or file")
    p.add_argument(
        "--radius-m", type=positive_float, default=25.0, help="positive radius in metres (default 25)"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    _add_dataset_args(p)
    p.set_defaults(func=_dataset_info)

    p = sub.add_parser(
        "index",
        help="build a versioned index from a dataset",
        description="Extract local features, train vocabularies, build the BoVW inverted file "
        "and VLAD + PCA-whitening + faiss, and publish a new index version. Resumable.",
    )
    p.add_argument("dataset", help="dataset folder or file (its database images are indexed)")
    p.add_argument("--out", required=True, help="index directory (a new version is added)")
    p.add_argument(
        "--preset",
        default="default",
        choices=sorted(PRESETS),
        help="configuration preset: default; fast (480 px, 1000 keypoints); accurate (SIFT from the doubled "
        "image: 2-3x the RANSAC inliers on wide-baseline photos, ~4x the extraction time); small (a "
        "database of tens of images)",
    )
    p.add_argument("--set", help='JSON overrides, e.g. \'{"vlad": {"pca_dim": 128}}\'')
    p.add_argument("--vocabulary", help="reuse the vocabulary and PCA of another index (for small databases)")
    p.add_argument(
        "--netvlad",
        metavar="MODEL.onnx",
        help="learned global descriptor from this model (a trained NetVLAD from `vpr export`) instead of "
        "the default ImageNet EfficientNet-Lite0 GeM pyramid",
    )
    p.add_argument(
        "--no-cnn",
        action="store_true",
        help="no learned global descriptor: the classic local-feature methods only (bovw, vlad)",
    )
    p.add_argument("--workers", type=positive_int, help="processes (default: all cores)")
    p.add_argument(
        "--backend",
        choices=sorted(BACKENDS),
        help="where descriptors are searched: faiss (embedded, default) or milvus (Lite file or server)",
    )
    p.add_argument(
        "--milvus-uri",
        metavar="URI",
        help="Milvus Lite folder (default INDEX/milvus.db) or server, e.g. http://host:19530 "
        "(token in VPR_MILVUS_TOKEN)",
    )
    p.add_argument("--milvus-collection", metavar="NAME", help="collection name (default: from --out)")
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="local",
        help="local: a process pool on this machine (default); ray: Ray tasks over a cluster",
    )
    p.add_argument(
        "--address", help="Ray cluster address (e.g. ray://head:10001 or auto; default: start Ray locally)"
    )
    _add_dataset_args(p)
    p.set_defaults(func=_index)

    p = sub.add_parser(
        "query",
        help="find the places that match a photo",
        description="Rank database images for a query photo and estimate its position.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("image", help="query image file")
    p.add_argument("--method", default="fused", choices=METHODS, help="retrieval method (default fused)")
    p.add_argument("--top-k", type=positive_int, default=10, help="matches to print (default 10)")
    _add_verify_args(p)
    p.add_argument("--lat", type=latitude, help="position prior: latitude")
    p.add_argument("--lon", type=longitude, help="position prior: longitude")
    p.add_argument(
        "--radius-m", type=positive_float, default=500.0, help="position prior radius (default 500 m)"
    )
    p.add_argument("--show", metavar="OUT.png", help="draw the query, top matches and inlier lines")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--inliers", action="store_true", help="with --json: include the inlier correspondences")
    p.set_defaults(func=_query)

    p = sub.add_parser(
        "eval",
        help="recall@N, PR and latency of a query set against an index",
        description="Evaluate a query set (any dataset the readers accept: its queries, or all its "
        "images when it has no query split) against an index, per method and stage.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("queries", help="query dataset (folder or file)")
    p.add_argument("--out", required=True, help="output folder for the report")
    p.add_argument("--methods", help="comma-separated methods (default: all the index supports)")
    p.add_argument(
        "--recall",
        type=recall_list,
        default=(1, 5, 10, 20),
        help="comma-separated N of recall@N (default 1,5,10,20)",
    )
    p.add_argument(
        "--radius-m", type=positive_float, default=25.0, help="positive radius in metres (default 25)"
    )
    _add_verify_args(p)
    p.add_argument("--limit", type=positive_int, help="evaluate only the first N queries")
    _add_dataset_args(p)
    p.set_defaults(func=_eval)

    p = sub.add_parser(
        "train",
        help="train NetVLAD with the weakly supervised GPS triplet loss (needs torch)",
        description="Train NetVLAD on a geotagged dataset: positives within 10 m, negatives beyond 25 m, "
        "hard negatives mined from a refreshed descriptor cache. Resumes from RUN_DIR.",
    )
    p.add_argument("--db", required=True, help="training dataset (database + queries, with positions)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, state, history)")
    p.add_argument("--epochs", type=positive_int, help="epochs (default 6)")
    p.add_argument("--set", help='JSON training options, e.g. \'{"lr": 0.01, "input_size": [320, 240]}\'')
    _add_dataset_args(p)
    p.set_defaults(func=_train)

    p = sub.add_parser(
        "export",
        help="export NetVLAD (with PCA-whitening) to a single ONNX file",
        description="Export the best checkpoint of a training run, or with --init-only the k-means-"
        "initialised NetVLAD of a database, to one ONNX file for `vpr index --netvlad`.",
    )
    p.add_argument("run_dir", nargs="?", help="training run directory")
    p.add_argument("--out", required=True, help="output .onnx file")
    p.add_argument("--init-only", action="store_true", help="no training: k-means initialisation on --db")
    p.add_argument("--db", help="dataset for --init-only")
    p.add_argument("--pca-dim", type=positive_int, help="whitened output dimension (default 256)")
    _add_dataset_args(p)
    p.set_defaults(func=_export)

    p = sub.add_parser(
        "serve",
        help="serve an index over HTTP (API + web page)",
        description="Start the HTTP service: POST /v1/query, /v1/images, GET /v1/index, /metrics, "
        "a web page at /. Limits also come from VPR_* environment variables.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument(
        "--port", type=bounded(int, 0, 65535), default=8000, help="port (default 8000; 0: any free)"
    )
    p.add_argument("--max-upload-bytes", type=positive_int, help="upload size cap (default 20 MiB)")
    p.add_argument("--max-pixels", type=positive_int, help="decoded-pixel cap (default 40 Mpx)")
    p.add_argument("--max-concurrency", type=positive_int, help="queries computed at once (default 2)")
    p.add_argument(
        "--max-queue", type=bounded(int, 0), help="queries waiting for a slot before 503 (default 64)"
    )
    p.add_argument(
        "--request-timeout-s",
        type=bounded(float, 0, open_lo=True),
        help="per-request budget before 504 (default 30)",
    )
    p.set_defaults(func=_serve)

    p = sub.add_parser(
        "compact",
        help="fold added/removed images into a new index version",
        description="Write a new version holding the index's images after the additions and "
        "removals made through the service, keeping image ids, and empty the log.",
    )
    p.add_argument("index", help="index directory")
    p.set_defaults(func=_compact)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
