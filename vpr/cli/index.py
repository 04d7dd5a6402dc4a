"""`vpr index`: build a versioned index from a dataset."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, VprIndexError
from ..kinds import KINDS, model_kinds
from ..log import logger
from .args import add_dataset_args, json_option, load_dataset_arg, positive_int
from .commands import summary


def register(sub) -> None:
    from ..config import PRESETS

    p = sub.add_parser(
        "index",
        help=summary("index"),
        description="Extract local features and the learned global descriptor, train vocabularies, build "
        "the BoVW inverted file and VLAD + PCA-whitening + faiss, and publish a new index version. Resumable.",
    )
    p.add_argument("dataset", help="dataset folder or file (its database images are indexed)")
    p.add_argument("--out", required=True, help="index directory (a new version is added)")
    p.add_argument(
        "--preset",
        default=None,
        choices=sorted(PRESETS),
        help="configuration preset: default; fast (480 px, 1000 keypoints); accurate (SIFT from the doubled "
        "image: 2-3x the RANSAC inliers on wide-baseline photos, ~4x the extraction time); small (a "
        "database of tens of images). Default: the preset of the index's current version, else default",
    )
    p.add_argument(
        "--set",
        help='JSON overrides, e.g. \'{"vlad": {"pca_dim": 128}}\'; its "query" section records the index\'s '
        "default query options (vpr.options), which no image is extracted again for",
    )
    p.add_argument("--vocabulary", help="reuse the vocabulary and PCA of another index (for small databases)")
    p.add_argument(
        "--model",
        "--netvlad",
        dest="model",
        metavar="MODEL.onnx",
        help="learned global descriptor from this model (`vpr train` + `vpr export`: the fine-tuned "
        "default, or a NetVLAD) instead of the default ImageNet EfficientNet-Lite0 GeM pyramid "
        "(--netvlad is the same option)",
    )
    p.add_argument(
        "--kinds",
        metavar="KIND,KIND",
        help="the learned descriptor kinds to compute, each searched on its own and fused (default learned; "
        "e.g. learned,lite1: the default network and an EfficientNet-Lite1 pyramid beside it). Registered: "
        + ", ".join(f"{k} ({KINDS.get(k).summary})" for k in model_kinds()),
    )
    p.add_argument(
        "--no-cnn",
        action="store_true",
        help="no learned global descriptor: the classic local-feature methods only (bovw, vlad)",
    )
    p.add_argument(
        "--no-xfeat",
        action="store_true",
        help="no XFeat features: the learned descriptor's near-ties are not broken by XFeat geometry",
    )
    p.add_argument(
        "--sfm",
        metavar="MODEL",
        help="a COLMAP sparse model of the database images (binary or text; `vpr sfm` builds one): their "
        "poses and 3D points are kept, so `vpr query --pose` answers a camera pose (needs pycolmap). "
        "Without --preset, a model of `vpr sfm` gives its preset, so the keypoints coincide",
    )
    p.add_argument("--workers", type=positive_int, help="processes (default: all cores)")
    p.add_argument(
        "--force",
        action="store_true",
        help="publish a new version even when the current one indexes the same images with the same options",
    )
    p.add_argument(
        "--discard-changes",
        action="store_true",
        help="rebuild an index whose live additions/removals no version holds yet, dropping them "
        "(without it such a rebuild is refused: `vpr compact` keeps them in a version first)",
    )
    _add_engine_args(p)
    add_dataset_args(p)
    p.set_defaults(func=run)


def _add_engine_args(p) -> None:
    """Where the descriptors are searched and where the per-image work runs."""
    from ..backends import BACKENDS
    from ..parallel import ENGINES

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
        choices=ENGINES.names(),
        default="local",
        help="local: a process pool on this machine (default); ray: Ray tasks over a cluster",
    )
    p.add_argument(
        "--address", help="Ray cluster address (e.g. ray://head:10001 or auto; default: start Ray locally)"
    )


def overrides(args) -> dict:
    """The configuration overrides that --set and the other options make (ConfigError when they clash)."""
    out = json_option(args.set, "--set") or {}
    if args.backend:
        out["backend"] = args.backend
    milvus = {k: v for k, v in (("uri", args.milvus_uri), ("collection", args.milvus_collection)) if v}
    if milvus:
        if (args.backend or out.get("backend")) != "milvus":
            raise ConfigError("--milvus-uri and --milvus-collection need --backend milvus")
        out["milvus"] = {**out.get("milvus", {}), **milvus}
    if args.address and args.engine != "ray":
        raise ConfigError("--address needs --engine ray")
    if args.kinds is not None:
        out["learned"] = {**out.get("learned", {}), "kinds": [k.strip() for k in args.kinds.split(",")]}
    if args.no_cnn:
        if args.model or args.kinds:
            raise ConfigError(f"--no-cnn and {'--model' if args.model else '--kinds'} exclude each other")
        out["learned"] = {**out.get("learned", {}), "enabled": False}
    if args.no_xfeat or args.no_cnn:
        out["xfeat"] = {**out.get("xfeat", {}), "enabled": False}
    return out


def run(args) -> None:
    from .. import config
    from ..index import build

    preset = args.preset or _model_preset(args.sfm) or _current_preset(Path(args.out))
    conf = config.resolve(preset, overrides(args))
    before = _current_version(Path(args.out))
    version = build.main(
        conf,
        load_dataset_arg(args.dataset, args),
        Path(args.out),
        Path(args.vocabulary) if args.vocabulary else None,
        args.workers,
        Path(args.model) if args.model else None,
        engine=args.engine,
        address=args.address,
        force=args.force,
        preset=preset,
        discard_changes=args.discard_changes,
        sfm=Path(args.sfm) if args.sfm else None,
    )
    print(f"up to date: {version}" if version == before else f"published {version}")


def _model_preset(model: str | None) -> str | None:
    """The index preset a model of `vpr sfm` is for (its vpr.json), or None for another tool's model."""
    if not model:
        return None
    from ..sfm import model_preset

    preset = model_preset(Path(model))
    if preset:
        logger.info("preset %r: the one the model %s is for (`vpr sfm`)", preset, model)
    return preset


def _current_version(out: Path) -> Path | None:
    from ..index import store

    try:
        return store.current_version(out) if (out / "CURRENT").is_file() else None
    except VprIndexError:
        return None


def _current_preset(out: Path) -> str:
    """The preset the index's current version was built with (a new version keeps it), else default."""
    import json

    from ..index import store

    try:
        preset = json.loads((store.current_version(out) / "manifest.json").read_text()).get("preset")
    except (VprIndexError, OSError, ValueError):
        return "default"
    if preset and preset != "default":
        logger.info("keeping the preset %r of %s (give --preset to change it)", preset, out)
    return preset or "default"
