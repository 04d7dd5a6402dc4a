"""`vpr train` and `vpr export`: NetVLAD trained with the weakly supervised GPS triplet loss, exported to
ONNX (both need the train extra, torch)."""

from __future__ import annotations

from pathlib import Path

from ..errors import VprError
from .args import add_dataset_args, json_option, load_dataset_arg, positive_int, training_module
from .commands import summary


def register(sub) -> None:
    from training.conf import HEAD_DEFAULTS, HEADS, default_conf  # torch-free: what the help shows

    p = sub.add_parser(
        "train",
        help=summary("train"),
        description="Teach the learned global descriptor your domain with the weakly supervised ranking "
        f"loss of NetVLAD: positives within {default_conf['pos_radius_m']:g} m (or "
        f"+-{default_conf['pos_places']} place numbers), negatives beyond "
        f"{default_conf['neg_radius_m']:g} m ({default_conf['neg_places']} places), hard negatives mined "
        "from a refreshed descriptor cache. Reads a benchmark root, a CSV manifest with a role column, a "
        "folder pair with place labels, or one geotagged traverse (its frames are their own queries). "
        "Validates each epoch on a place-disjoint stretch at the end of the route, beside the untrained "
        "default, and keeps the best epoch. Resumes from --out. Then `vpr export RUN --out model.onnx` "
        "and `vpr index DB --out IDX --model model.onnx`.",
    )
    p.add_argument("--db", required=True, help="training dataset (positions or place labels)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, state, history)")
    p.add_argument(
        "--head",
        choices=HEADS,
        help="pyramid: fine-tune the default descriptor (default; minutes on a CPU); netvlad: train the "
        "paper's NetVLAD from a k-means initialisation (for comparison)",
    )
    epochs = HEAD_DEFAULTS["pyramid"].get("epochs", default_conf["epochs"])
    p.add_argument(
        "--epochs", type=positive_int, help=f"epochs (default {epochs}; netvlad {default_conf['epochs']})"
    )
    p.add_argument("--set", help='JSON training options, e.g. \'{"lr": 0.01, "input_size": [320, 240]}\'')
    add_dataset_args(p)
    p.set_defaults(func=train)

    p = sub.add_parser(
        "export",
        help=summary("export"),
        description="Export the best epoch of a training run, or with --init-only the k-means-"
        "initialised NetVLAD of a database, to one ONNX file for `vpr index --model`. A fine-tuned "
        "default descriptor whose validation R@1 is below the untrained default's is refused (--force).",
    )
    p.add_argument("run_dir", nargs="?", help="training run directory")
    p.add_argument("--out", required=True, help="output .onnx file")
    p.add_argument("--init-only", action="store_true", help="no training: k-means initialisation on --db")
    p.add_argument("--db", help="dataset for --init-only")
    p.add_argument(
        "--pca-dim",
        type=positive_int,
        help=f"NetVLAD: whitened output dimension (default {default_conf['pca_dim']})",
    )
    p.add_argument(
        "--force", action="store_true", help="export even a model that validates below the untrained default"
    )
    add_dataset_args(p)
    p.set_defaults(func=export)


def train(args) -> None:
    module = training_module("train")
    conf = json_option(args.set, "--set")
    if args.epochs is not None:
        conf["epochs"] = args.epochs
    if args.head is not None:
        conf["head"] = args.head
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
        if not (Path(args.run_dir) / "run.json").is_file():
            raise VprError(f"{args.run_dir}: the run has not finished an epoch yet (no run.json); resume it")
        out = module.main(Path(args.out), run_dir=Path(args.run_dir), pca_dim=args.pca_dim, force=args.force)
    print(f"wrote {out}")
