"""`vpr train`: weakly supervised NetVLAD training from GPS (positives <= 10 m, negatives > 25 m).

The last `train_blocks` (2) backbone blocks are fine-tuned with the NetVLAD layer; the frozen part
before them runs once per image and its maps are cached (`cache_frozen`), so a step costs two MBConv
blocks and the pooling, and CPU training takes minutes. `train_blocks: 0` trains the NetVLAD layer
only; `cache_frozen: false` runs the whole network at every step (memory stays flat on a large set).
Options and their defaults: `training.conf`; what export shares with training: `training.features`.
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
from vpr.errors import DatasetError, require_folder
from vpr.geo import metric_coords
from vpr.log import logger
from vpr.metrics import recall_at_n

from .conf import default_conf, validate
from .data import load_inputs
from .features import backbone_features, init_netvlad
from .loss import ranking_loss
from .mining import GPSMiner, needs_refresh
from .model import NetVLADModel

__all__ = ["default_conf", "main", "validate"]


def _positions(images) -> np.ndarray:
    c = coords(images)
    return metric_coords(c["lat"], c["lon"], c["east"], c["north"], c["zones"])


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
    run = Run(dataset, run_dir, conf)
    stale = 0
    for epoch in range(run.state["epoch"], conf["epochs"]):
        t0 = time.perf_counter()
        loss = run.epoch(epoch)
        r5 = run.validate()
        logger.info("epoch %d: loss %.4f, validation recall@5 %.3f", epoch + 1, loss, r5)
        stale = 0 if run.checkpoint(epoch + 1, loss, r5, time.perf_counter() - t0) else stale + 1
        if stale >= conf["patience"]:
            logger.info("early stopping: no validation gain for %d epochs", stale)
            break
    run.save_state()
    record = {
        "conf": conf,
        "dataset": dataset.name,
        "database": [str(im.path) for im in dataset.database],
        # every image the model saw: `vpr eval` refuses to score queries among them
        "trained_on": [str(im.path.resolve()) for im in dataset.database + dataset.queries],
    }
    (run_dir / "run.json").write_text(json.dumps(record, indent=2))
    return run_dir / "best.safetensors"


class Run:
    """One training run: the mined tuples, the model and its optimiser, resumed from run_dir's state."""

    def __init__(self, dataset: Dataset, run_dir: Path, conf: dict):
        self.conf, self.dir = conf, run_dir
        train_q, val_q = _split(dataset, conf["val_fraction"])
        xb = _positions(dataset.database)
        c = conf
        self.miner = GPSMiner(
            xb,
            _positions(train_q),
            c["pos_radius_m"],
            c["neg_radius_m"],
            c["num_candidates"],
            c["num_hard"],
            c["seed"],
        )
        self.val_pos = GPSMiner(xb, _positions(val_q), 25.0, 25.0).positives
        self.trainable = self.miner.trainable()
        if len(self.trainable) == 0:
            raise DatasetError(f"{dataset.name}: no query has a database image within {c['pos_radius_m']} m")
        device = _device(c["device"])
        logger.info(
            "training NetVLAD on %r (%s): %d training queries (%d usable), %d validation queries; conf %s",
            dataset,
            device,
            len(train_q),
            len(self.trainable),
            len(val_q),
            json.dumps(c),
        )
        self.model = NetVLADModel(c["clusters"])
        paths = {"db": [im.path for im in dataset.database], "q": [im.path for im in train_q]}
        paths["val"] = [im.path for im in val_q]
        self.desc = Describer(
            self.model, paths, tuple(c["input_size"]), c["train_blocks"], device, c["cache_frozen"]
        )
        self._resume(device)

    def _resume(self, device) -> None:
        """The state and last checkpoint of an interrupted run, or the k-means initialisation (scored as
        epoch 0: the baseline to beat)."""
        state_path, ckpt = self.dir / "state.json", self.dir / "last.safetensors"
        fresh = {"epoch": 0, "best": -1.0, "history": []}
        self.state = json.loads(state_path.read_text()) if state_path.is_file() else fresh
        if ckpt.is_file():
            self.model.load_state_dict(load_file(ckpt))
            logger.info("resuming from %s at epoch %d", ckpt, self.state["epoch"])
        else:
            init_netvlad(self.model, self.desc.sample_features(), self.conf["seed"])
            self.model.to(device)
        self.opt = torch.optim.Adam(self.desc.parameters(), lr=self.conf["lr"])
        step = max(1, self.conf["epochs"] // 2)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, step_size=step, gamma=0.5)
        self.sched.last_epoch = self.state["epoch"]  # the schedule of the epochs already run
        for group in self.opt.param_groups:
            group["lr"] = self.conf["lr"] * 0.5 ** (self.state["epoch"] // step)
        self.rng = np.random.default_rng(self.conf["seed"] + self.state["epoch"])
        if self.state["epoch"] == 0:
            self.state["best"] = self.validate()
            self.state["history"].append(
                {"epoch": 0, "loss": None, "val_recall@5": self.state["best"], "seconds": 0.0}
            )
            save_file(self.model.state_dict(), self.dir / "best.safetensors")
            logger.info("k-means initialisation: validation recall@5 %.3f", self.state["best"])

    def epoch(self, epoch: int) -> float:
        """One pass over the trainable queries (hard negatives from a descriptor cache refreshed every
        cache_refresh queries); the mean triplet loss."""
        c, desc, miner = self.conf, self.desc, self.miner
        losses, order = [], self.rng.permutation(self.trainable)
        self.opt.zero_grad()
        for step, q in enumerate(tqdm(order, desc=f"epoch {epoch + 1}", unit="query")):
            if needs_refresh(step, c["cache_refresh"]):
                db_cache = desc.all("db")
            with torch.no_grad():
                dq = desc("q", [q]).cpu().numpy()[0]
            p, negs = miner.best_positive(q, dq, db_cache), miner.hard_negatives(q, dq, db_cache)
            vq, vdb = desc("q", [q]), desc("db", [p, *negs.tolist()])
            loss = ranking_loss(vq[0], vdb[:1], vdb[1:], c["margin"]) / c["queries_per_step"]
            loss.backward()
            losses.append(float(loss.detach()) * c["queries_per_step"])
            if (step + 1) % c["queries_per_step"] == 0:
                self.opt.step()
                self.opt.zero_grad()
        self.opt.step()
        self.sched.step()
        return float(np.mean(losses))

    def validate(self) -> float:
        """recall@5 of the validation queries against the database (places the training never sees)."""
        _, ranked = ann.exact_search(self.desc.all("db"), self.desc.all("val"), 5)
        return float(recall_at_n(list(ranked), self.val_pos, (5,))[5])

    def checkpoint(self, epoch: int, loss: float, r5: float, seconds: float) -> bool:
        """Save the last checkpoint and the state, and the best one when r5 improved (returned)."""
        self.state["history"].append(
            {"epoch": epoch, "loss": loss, "val_recall@5": r5, "seconds": round(seconds, 1)}
        )
        save_file(self.model.state_dict(), self.dir / "last.safetensors")
        better = r5 > self.state["best"]
        if better:
            self.state["best"] = r5
            save_file(self.model.state_dict(), self.dir / "best.safetensors")
        self.state["epoch"] = epoch
        self.save_state()
        return better

    def save_state(self) -> None:
        (self.dir / "state.json").write_text(json.dumps({**self.state, "conf": self.conf}, indent=2))
