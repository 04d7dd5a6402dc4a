"""`vpr train`: weakly supervised NetVLAD training from GPS (positives <= 10 m, negatives > 25 m).

The last `train_blocks` (2) backbone blocks are fine-tuned with the NetVLAD layer; the frozen part
before them runs once per image and its maps are cached (`cache_frozen`), so a step costs two MBConv
blocks and the pooling, and CPU training takes minutes. `train_blocks: 0` trains the NetVLAD layer
only; `cache_frozen: false` runs the whole network at every step (memory stays flat on a large set).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from vpr import ann
from vpr.datasets import Dataset
from vpr.datasets.base import coords
from vpr.errors import ConfigError, DatasetError, check_rules, int_rule, is_int, number_rule, require_folder
from vpr.geo import metric_coords
from vpr.log import logger
from vpr.vlad import PCAWhitening
from vpr.vocab import kmeans

from .data import load_inputs
from .loss import ranking_loss
from .mining import GPSMiner, needs_refresh
from .model import NetVLADModel

default_conf = {
    "input_size": [320, 240],
    "clusters": 64,
    "epochs": 6,
    "lr": 1e-4,
    "margin": 0.1,
    "pos_radius_m": 10.0,
    "neg_radius_m": 25.0,
    "num_candidates": 1000,
    "num_hard": 10,
    "cache_refresh": 200,
    "queries_per_step": 4,
    "val_fraction": 0.2,
    "patience": 3,
    "pca_dim": 256,
    "train_blocks": 2,
    "cache_frozen": True,
    "device": "auto",
    "seed": 0,
}


RULES = {
    "input_size": (
        lambda v: isinstance(v, list) and len(v) == 2 and all(is_int(x, 32) for x in v),
        "[width, height], integers >= 32",
    ),
    "clusters": int_rule(2),
    "epochs": int_rule(1),
    "lr": number_rule(0, open_lo=True),
    "margin": number_rule(0),
    "pos_radius_m": number_rule(0, open_lo=True),
    "neg_radius_m": number_rule(0, open_lo=True),
    "num_candidates": int_rule(1),
    "num_hard": int_rule(1),
    "cache_refresh": int_rule(1),
    "queries_per_step": int_rule(1),
    "val_fraction": number_rule(0, 1),
    "patience": int_rule(1),
    "pca_dim": int_rule(1),
    "train_blocks": int_rule(0),
    "cache_frozen": (lambda v: isinstance(v, bool), "true or false"),
    "device": (lambda v: isinstance(v, str) and v != "", "auto, cpu or a torch device name"),
    "seed": int_rule(0),
}


def validate(conf: dict) -> dict:
    """conf, once every training option is usable (ConfigError naming the option otherwise)."""
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ConfigError(f"unknown training options {sorted(unknown)}; valid: {sorted(default_conf)}")
    full = {**default_conf, **conf}
    check_rules(full, RULES)
    if full["neg_radius_m"] <= full["pos_radius_m"]:
        raise ConfigError(
            "neg_radius_m must be larger than pos_radius_m (negatives lie beyond the positives)"
        )
    return conf


def _positions(images) -> np.ndarray:
    c = coords(images)
    return metric_coords(c["lat"], c["lon"], c["east"], c["north"], c["zones"])


@torch.no_grad()
def backbone_features(
    model: NetVLADModel, paths, size, batch: int = 16, stop: int | None = None
) -> torch.Tensor:
    """[N, C, h, w] frozen backbone features (blocks before stop; all by default), with a progress bar."""
    out = []
    model.eval()
    for i in tqdm(range(0, len(paths), batch), desc="backbone", unit="batch"):
        out.append(model.backbone(torch.from_numpy(load_inputs(paths[i : i + batch], size)), stop=stop))
    return torch.cat(out)


def init_netvlad(model: NetVLADModel, feats: torch.Tensor, seed: int) -> None:
    """Centroids and assignment from k-means on L2-normalised local features of the database."""
    local = (
        torch.nn.functional.normalize(feats, dim=1).permute(0, 2, 3, 1).reshape(-1, feats.shape[1]).numpy()
    )
    rng = np.random.default_rng(seed)
    sample = local[rng.choice(len(local), min(len(local), 50_000), replace=False)]
    centroids = kmeans(sample, model.pool.centroids.shape[0], 20, seed)
    model.pool.init_from_kmeans(centroids, sample)


def _split(dataset: Dataset, val_fraction: float):
    """Training queries and validation queries (the validation ones are the last along northing, so the
    two sets share no place); without queries, the database images serve as queries."""
    queries = dataset.queries or dataset.database
    xq = _positions(queries)
    order = np.argsort(xq[:, 1], kind="stable")
    n_val = int(len(queries) * val_fraction)
    return [queries[i] for i in order[: len(order) - n_val]], [
        queries[i] for i in order[len(order) - n_val :]
    ]


def recall_at(db_desc: np.ndarray, q_desc: np.ndarray, positives: list[np.ndarray], n: int = 5) -> float:
    """recall@n of descriptor search (queries without positives excluded)."""
    _, I = ann.exact_search(db_desc, q_desc, n)
    hits = [np.isin(I[i], p).any() for i, p in enumerate(positives) if len(p)]
    return float(np.mean(hits)) if hits else float("nan")


class Describer:
    """NetVLAD descriptors of the database, training and validation images.

    The last train_blocks backbone blocks are trained with the NetVLAD layer; the frozen part before them
    runs once per image and its feature maps are cached (cache_frozen, CPU-friendly), or runs at every
    step with nothing cached (memory stays flat at Pittsburgh scale; for a GPU). BatchNorm statistics
    stay frozen (the model is kept in eval mode): one query tuple is far too small a batch for them.
    """

    def __init__(
        self,
        model: NetVLADModel,
        paths: dict[str, list[Path]],
        size,
        train_blocks: int,
        device,
        cache_frozen: bool = True,
    ):
        self.model, self.paths, self.size, self.device = model.to(device).eval(), paths, size, device
        self.split = len(model.backbone.blocks) - train_blocks  # blocks [split:] are trained
        for p in model.backbone.parameters():
            p.requires_grad = False
        for block in model.backbone.blocks[self.split :]:
            for p in block.parameters():
                p.requires_grad = True
        self.cache = {}
        if cache_frozen:
            self.cache = {
                k: backbone_features(model, v, size, stop=self.split).to(device) for k, v in paths.items()
            }

    def parameters(self) -> list:
        return [p for p in self.model.parameters() if p.requires_grad]

    @torch.no_grad()
    def sample_features(self, n: int = 500) -> torch.Tensor:
        """Backbone features of (up to n) database images, for the k-means initialisation."""
        if self.cache:
            return self.model.backbone(self.cache["db"][:n], start=self.split).cpu()
        return backbone_features(self.model, self.paths["db"][:n], self.size).cpu()

    def __call__(self, name: str, idx) -> torch.Tensor:
        """Descriptors [len(idx), D] of images idx of a set, with gradients when training."""
        if self.cache:
            return self.model.pool(self.model.backbone(self.cache[name][idx], start=self.split))
        x = torch.from_numpy(load_inputs([self.paths[name][i] for i in idx], self.size)).to(self.device)
        return self.model(x)

    @torch.no_grad()
    def all(self, name: str, batch: int = 64) -> np.ndarray:
        n = len(self.paths[name])
        return (
            torch.cat([self(name, list(range(i, min(n, i + batch)))) for i in range(0, n, batch)])
            .cpu()
            .numpy()
        )


def _device(name: str) -> torch.device:
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name)


def main(dataset: Dataset, run_dir: Path, conf: dict | None = None) -> Path:
    """Train (or resume) a NetVLAD model on dataset; returns the path of the best checkpoint."""
    require_folder(Path(run_dir), "--out")
    saved = run_dir / "state.json"
    previous = json.loads(saved.read_text()).get("conf", {}) if saved.is_file() else {}
    conf = validate({**default_conf, **previous, **(conf or {})})  # a resumed run keeps its own settings
    torch.manual_seed(conf["seed"])
    run_dir.mkdir(parents=True, exist_ok=True)
    if any(not im.has_position for im in dataset.database + dataset.queries):
        raise DatasetError(f"{dataset.name}: NetVLAD training needs positions (GPS/UTM) for every image")
    train_q, val_q = _split(dataset, conf["val_fraction"])
    xb = _positions(dataset.database)
    miner = GPSMiner(
        xb,
        _positions(train_q),
        conf["pos_radius_m"],
        conf["neg_radius_m"],
        conf["num_candidates"],
        conf["num_hard"],
        conf["seed"],
    )
    val_pos = GPSMiner(xb, _positions(val_q), 25.0, 25.0).positives
    trainable = miner.trainable()
    if len(trainable) == 0:
        raise DatasetError(f"{dataset.name}: no query has a database image within {conf['pos_radius_m']} m")
    device = _device(conf["device"])
    logger.info(
        "training NetVLAD on %r (%s): %d training queries (%d usable), %d validation queries; conf %s",
        dataset,
        device,
        len(train_q),
        len(trainable),
        len(val_q),
        json.dumps(conf),
    )
    model = NetVLADModel(conf["clusters"])
    paths = {
        "db": [im.path for im in dataset.database],
        "q": [im.path for im in train_q],
        "val": [im.path for im in val_q],
    }
    desc = Describer(
        model, paths, tuple(conf["input_size"]), conf["train_blocks"], device, conf["cache_frozen"]
    )
    state_path, ckpt = run_dir / "state.json", run_dir / "last.safetensors"
    state = (
        json.loads(state_path.read_text())
        if state_path.is_file()
        else {"epoch": 0, "best": -1.0, "history": []}
    )
    if ckpt.is_file():
        model.load_state_dict(load_file(ckpt))
        logger.info("resuming from %s at epoch %d", ckpt, state["epoch"])
    else:
        init_netvlad(model, desc.sample_features(), conf["seed"])
        model.to(device)
    opt = torch.optim.Adam(desc.parameters(), lr=conf["lr"])
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, conf["epochs"] // 2), gamma=0.5)
    for _ in range(state["epoch"]):
        sched.step()
    rng = np.random.default_rng(conf["seed"] + state["epoch"])
    stale = 0
    if state["epoch"] == 0:  # the k-means-initialised model is the baseline to beat
        state["best"] = recall_at(desc.all("db"), desc.all("val"), val_pos)
        state["history"].append({"epoch": 0, "loss": None, "val_recall@5": state["best"], "seconds": 0.0})
        save_file(model.state_dict(), run_dir / "best.safetensors")
        logger.info("k-means initialisation: validation recall@5 %.3f", state["best"])
    for epoch in range(state["epoch"], conf["epochs"]):
        t0 = time.perf_counter()
        losses, order = [], rng.permutation(trainable)
        opt.zero_grad()
        for step, q in enumerate(tqdm(order, desc=f"epoch {epoch + 1}", unit="query")):
            if needs_refresh(step, conf["cache_refresh"]):
                db_cache = desc.all("db")
            with torch.no_grad():
                dq = desc("q", [q]).cpu().numpy()[0]
            p = miner.best_positive(q, dq, db_cache)
            negs = miner.hard_negatives(q, dq, db_cache)
            vq, vdb = desc("q", [q]), desc("db", [p, *negs.tolist()])
            loss = ranking_loss(vq[0], vdb[:1], vdb[1:], conf["margin"]) / conf["queries_per_step"]
            loss.backward()
            losses.append(float(loss.detach()) * conf["queries_per_step"])
            if (step + 1) % conf["queries_per_step"] == 0:
                opt.step()
                opt.zero_grad()
        opt.step()
        sched.step()
        r5 = recall_at(desc.all("db"), desc.all("val"), val_pos)
        state["history"].append(
            {
                "epoch": epoch + 1,
                "loss": float(np.mean(losses)),
                "val_recall@5": r5,
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
        logger.info("epoch %d: loss %.4f, validation recall@5 %.3f", epoch + 1, np.mean(losses), r5)
        save_file(model.state_dict(), ckpt)
        if r5 > state["best"]:
            state["best"], stale = r5, 0
            save_file(model.state_dict(), run_dir / "best.safetensors")
        else:
            stale += 1
        state["epoch"] = epoch + 1
        state_path.write_text(json.dumps({**state, "conf": conf}, indent=2))
        if stale >= conf["patience"]:
            logger.info("early stopping: no validation gain for %d epochs", stale)
            break
    state_path.write_text(json.dumps({**state, "conf": conf}, indent=2))
    run = {"conf": conf, "dataset": dataset.name, "database": [str(im.path) for im in dataset.database]}
    (run_dir / "run.json").write_text(json.dumps(run, indent=2))
    return run_dir / "best.safetensors"


def fit_whitening(model: NetVLADModel, db_desc: np.ndarray, dim: int) -> None:
    """PCA-whitening of the trained descriptors, folded into the model as a linear layer."""
    pca = PCAWhitening.fit(db_desc, dim)
    model.set_whitening(pca.mean, pca.proj)
