"""`vpr export`: a trained (or k-means-initialised) NetVLAD, PCA-whitening included, as one ONNX file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vpr.datasets import Dataset
from vpr.log import logger

from .checkpoints import load_weights, run_file
from .conf import default_conf
from .data import load_inputs
from .features import backbone_features, fit_whitening, init_netvlad
from .model import NetVLADModel
from .onnx_file import write_onnx


def build_model(run_dir: Path | None, dataset: Dataset | None, conf: dict) -> tuple[NetVLADModel, list[Path]]:
    """The model of a run (best checkpoint) or, with dataset and no run, the k-means initialised one."""
    model = NetVLADModel(conf["clusters"]).eval()
    if run_dir is not None:
        load_weights(model, run_dir / "best.safetensors")
        db_paths = [Path(p) for p in run_file(run_dir, "run.json", "database")["database"]]
    else:
        db_paths = [im.path for im in dataset.database]
        init_netvlad(model, backbone_features(model, db_paths, tuple(conf["input_size"])), conf["seed"])
    return model, db_paths


@torch.no_grad()
def main(
    out: Path,
    run_dir: Path | None = None,
    dataset: Dataset | None = None,
    pca_dim: int | None = None,
    options: dict | None = None,
    force: bool = False,
) -> Path:
    """Write a single-file ONNX model to out. A run of the pyramid head: the fine-tuned default descriptor
    (refused when it validates below the untrained default, unless force). A NetVLAD run, or a
    k-means-initialised NetVLAD of dataset: the whitening fitted on the database descriptors; options
    (training options such as input_size) shape a k-means-initialised model, a run keeps its own."""
    record = run_file(run_dir, "run.json", "conf", "head") if run_dir is not None else {}
    if record.get("head") == "pyramid":
        from .pyramid import export as export_pyramid

        return export_pyramid(run_dir, out, force)
    if run_dir is not None:
        from .gate import refuse_worse

        refuse_worse(run_dir, run_file(run_dir, "state.json", "untrained"), force)
    run_conf = record.get("conf", {})
    conf = {**default_conf, **(options or {}), **run_conf}
    model, db_paths = build_model(run_dir, dataset, conf)
    size = tuple(conf["input_size"])
    feats = backbone_features(model, db_paths, size)
    fit_whitening(model, model.pool(feats).numpy(), pca_dim or conf["pca_dim"])
    dim = model.whiten.out_features
    meta = {
        "input_size": list(size),
        "normalisation": "grayscale x3, /255, ImageNet mean/std",
        "dim": dim,
        "clusters": conf["clusters"],
        "trained": run_dir is not None,
        "trained_on": record.get("trained_on", []),
    }
    example = torch.from_numpy(load_inputs(db_paths[:1], size))
    batch = {"image": {0: "batch"}, "descriptor": {0: "batch"}}
    write_onnx(model, example, out, meta, ["descriptor"], batch)
    logger.info(
        "exported %s NetVLAD (%d-d, input %dx%d) to %s",
        "trained" if run_dir else "k-means-initialised",
        dim,
        size[0],
        size[1],
        out,
    )
    return out


@torch.no_grad()
def parity(model_path: Path, torch_model: NetVLADModel, grays: list[np.ndarray]) -> float:
    """Smallest cosine between onnxruntime and torch descriptors on the given images."""
    from vpr.learned import LearnedEncoder, preprocess

    enc = LearnedEncoder(model_path)
    a = enc(grays)
    b = torch_model(torch.from_numpy(np.stack([preprocess(g, enc.size) for g in grays]))).numpy()
    return float(((a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))).min())
