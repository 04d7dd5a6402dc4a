"""`vpr train`: weakly supervised training from GPS or place labels (positives <= 10 m, negatives > 25 m).

Two heads. `pyramid` (the default) fine-tunes the default learned descriptor of every index: a linear
map per pyramid part over the frozen network (`training.pyramid`). `netvlad` trains the paper's model:
the last `train_blocks` (2) backbone blocks are fine-tuned with the NetVLAD layer; the frozen part
before them runs once per image and its maps are cached (`cache_frozen`), so a step costs two MBConv
blocks and the pooling, and CPU training takes minutes. `train_blocks: 0` trains the NetVLAD layer
only; `cache_frozen: false` runs the whole network at every step (memory stays flat on a large set).
Options and their defaults: `training.conf`; what export shares with training: `training.features`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from vpr.datasets import Dataset
from vpr.errors import DatasetError, require_folder
from vpr.log import logger

from .checkpoints import Checkpointed, load_optimizer, run_file
from .conf import default_conf, validate, with_defaults
from .data import load_inputs
from .features import backbone_features, init_netvlad
from .loss import ranking_loss
from .mining import needs_refresh
from .model import NetVLADModel
from .supervision import Supervision

__all__ = ["default_conf", "main", "validate"]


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
    """Train (or resume) on dataset; returns the path of the best checkpoint. A resumed run keeps its
    own settings (and head); the options given override them."""
    require_folder(Path(run_dir), "--out")
    saved = run_dir / "state.json"
    previous = run_file(run_dir, "state.json")["conf"] if saved.is_file() else {}
    conf = validate(with_defaults({**previous, **(conf or {})}))
    torch.manual_seed(conf["seed"])
    seen = [str(im.path.resolve()) for im in dataset.database + dataset.queries]
    if saved.is_file():
        _refuse_other_data(run_dir, dataset, seen)
    run_dir.mkdir(parents=True, exist_ok=True)
    # what the run is on, written before the first epoch: an interrupted run is resumed on the same images
    (run_dir / "run.json").write_text(json.dumps({"dataset": dataset.name, "trained_on": seen}, indent=2))
    device = _device(conf["device"])
    record = {"conf": conf, "head": conf["head"], "dataset": dataset.name}
    if conf["head"] == "pyramid":
        from .pyramid import train as train_pyramid

        state = train_pyramid(dataset, run_dir, conf, device)
        record |= {"colour": state["colour"], "split": state["split"]}
    else:
        _train_netvlad(dataset, run_dir, conf, device)
    record |= {
        "database": [str(im.path) for im in dataset.database],
        # every image the model saw: `vpr eval` refuses to score queries among them
        "trained_on": seen,
    }
    (run_dir / "run.json").write_text(json.dumps(record, indent=2))
    return run_dir / "best.safetensors"


def _refuse_other_data(run_dir: Path, dataset: Dataset, seen: list[str]) -> None:
    """DatasetError when run_dir holds a run on other images than dataset's: resuming would go on from the
    run's epoch on images it never mined, and the record of what the model saw would miss the first ones
    (so `vpr eval`'s overlap guard would too)."""
    if not (run_dir / "run.json").is_file():
        logger.warning("%s: resuming a run that does not record what it was trained on", run_dir)
        return
    try:
        before = json.loads((run_dir / "run.json").read_text())
        earlier = set(before["trained_on"])
    except (OSError, ValueError, KeyError, TypeError):
        raise DatasetError(
            f"{run_dir}: a training run without a readable run.json (what it was trained on); give a new --out"
        ) from None
    if earlier != set(seen):
        raise DatasetError(
            f"{run_dir}: this run was trained on {before.get('dataset', '?')!r} ({len(earlier)} images) and "
            f"{dataset.name!r} is another set ({len(set(seen) - earlier)} of its {len(set(seen))} images are "
            "new to it); resuming would mix them: give a new --out"
        )


def _train_netvlad(dataset: Dataset, run_dir: Path, conf: dict, device) -> None:
    from .fit import fit

    fit(Run(dataset, run_dir, conf, device), conf)


class Run(Checkpointed):
    """One training run: the mined tuples, the model and its optimiser, resumed from run_dir's state."""

    def __init__(self, dataset: Dataset, run_dir: Path, conf: dict, device):
        self.conf, self.dir = conf, run_dir
        c = conf
        sup = Supervision.of(dataset, conf)
        split = sup.split(conf["val_fraction"])
        self.dataset, self.split = dataset, split
        self.miner = split.miner(conf)
        self.val_pos, self.val_self = split.val_positives(), split.val_selves()
        self.trainable = self.miner.trainable()
        split.check(dataset.name, len(self.trainable))
        logger.info(
            "training NetVLAD on %r (%s): %s; conf %s", dataset, device, split.describe(), json.dumps(c)
        )
        self.model = NetVLADModel(c["clusters"])
        db = [im.path for im in dataset.database]
        qs = db if sup.self_query else [im.path for im in dataset.queries]
        paths = {"db": [db[i] for i in split.train_db], "q": [qs[i] for i in split.train_q]}
        paths |= {"val_db": [db[i] for i in split.val_db], "val": [qs[i] for i in split.val_q]}
        self.desc = Describer(
            self.model, paths, tuple(c["input_size"]), c["train_blocks"], device, c["cache_frozen"]
        )
        self._resume(device)

    def _resume(self, device) -> None:
        """The state and last checkpoint of an interrupted run, or the k-means initialisation (scored as
        epoch 0: the baseline to beat)."""
        if not self.load_state():
            init_netvlad(self.model, self.desc.sample_features(), self.conf["seed"])
            self.model.to(device)
        self.opt = torch.optim.Adam(self.desc.parameters(), lr=self.conf["lr"])
        step = max(1, self.conf["epochs"] // 2)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, step_size=step, gamma=0.5)
        self.sched.last_epoch = self.state["epoch"]  # the schedule of the epochs already run
        for group in self.opt.param_groups:
            group["lr"] = self.conf["lr"] * 0.5 ** (self.state["epoch"] // step)
        opt_path = self.dir / "optimizer.pt"
        if self.state["epoch"] > 0 and opt_path.is_file():  # Adam's moments: a resumed run goes on as one
            load_optimizer(self.opt, opt_path)
        if self.state["epoch"] == 0:
            from .pyramid import untrained_validation

            r = self.validate()
            self.state["best"] = {"epoch": 0, **r}
            self.state["untrained"] = untrained_validation(self.dataset, self.split, self.dir)
            self.state["history"].append(
                {"epoch": 0, "loss": None, "val_recall@1": r["recall@1"], "val_recall@5": r["recall@5"]}
            )
            self.state["history"][-1]["seconds"] = 0.0
            save_file(self.model.state_dict(), self.dir / "best.safetensors")
            u = self.state["untrained"]
            logger.info(
                "k-means initialisation: validation recall@1 %.3f, recall@5 %.3f (untrained default "
                "descriptor %.3f, %.3f)",
                r["recall@1"],
                r["recall@5"],
                u["recall@1"],
                u["recall@5"],
            )

    def save_extra(self) -> None:
        torch.save(self.opt.state_dict(), self.dir / "optimizer.pt")

    def epoch(self, epoch: int) -> float:
        """One pass over the trainable queries (hard negatives from a descriptor cache refreshed every
        cache_refresh queries); the mean triplet loss."""
        c, desc, miner = self.conf, self.desc, self.miner
        losses, order = [], self.epoch_rng(epoch).permutation(self.trainable)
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

    def validate(self) -> dict[str, float]:
        """R@1 / R@5 of the validation queries against the validation database (a stretch of the route
        no training query or its positives and negatives reach)."""
        from .fit import validation_recall

        return validation_recall(self.desc.all("val_db"), self.desc.all("val"), self.val_pos, self.val_self)

    def trained(self):
        return self.model
