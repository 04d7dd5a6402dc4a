"""`vpr train` and `vpr export`: NetVLAD trained with the weakly supervised GPS triplet loss, exported to
ONNX (both need the train extra, torch)."""

from __future__ import annotations

from pathlib import Path

from ..errors import VprError
from .args import add_dataset_args, json_option, load_dataset_arg, positive_int, training_module


def register(sub) -> None:
    from training.conf import default_conf  # torch-free: the defaults the help shows

    p = sub.add_parser(
        "train",
        help="train NetVLAD with the weakly supervised GPS triplet loss (needs torch)",
        description=f"Train NetVLAD on a geotagged dataset: positives within {default_conf['pos_radius_m']:g} "
        f"m, negatives beyond {default_conf['neg_radius_m']:g} m, hard negatives mined from a refreshed "
        "descriptor cache. Resumes from RUN_DIR.",
    )
    p.add_argument("--db", required=True, help="training dataset (database + queries, with positions)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, state, history)")
    p.add_argument("--epochs", type=positive_int, help=f"epochs (default {default_conf['epochs']})")
    p.add_argument("--set", help='JSON training options, e.g. \'{"lr": 0.01, "input_size": [320, 240]}\'')
    add_dataset_args(p)
    p.set_defaults(func=train)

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
    p.add_argument(
        "--pca-dim", type=positive_int, help=f"whitened output dimension (default {default_conf['pca_dim']})"
    )
    add_dataset_args(p)
    p.set_defaults(func=export)


def train(args) -> None:
    module = training_module("train")
    conf = json_option(args.set, "--set")
    if args.epochs is not None:
        conf["epochs"] = args.epochs
    module.validate(conf)  # before the dataset is read
    best = module.main(load_dataset_arg(args.db, args), Path(args.out), conf)
    print(f"best checkpoint: {best}")


def export(args) -> None:
    module = training_module("export")
    if args.init_only:
        if not args.db:
            raise VprError("--init-only needs --db DATASET (the database to initialise the centroids on)")
        out = module.main(Path(args.out), dataset=load_dataset_arg(args.db, args), pca_dim=args.pca_dim)
    else:
        if not args.run_dir or not (Path(args.run_dir) / "best.safetensors").is_file():
            raise VprError(
                f"{args.run_dir}: not a training run (no best.safetensors); train with `vpr train`"
            )
        out = module.main(Path(args.out), run_dir=Path(args.run_dir), pca_dim=args.pca_dim)
    print(f"wrote {out}")
