"""Fine-tuning the default learned descriptor on the user's own places (`vpr train`, head `pyramid`).

The default descriptor (ImageNet EfficientNet-Lite0, a spatial GeM pyramid over three of its stages,
`vpr.models.DEFAULT_MODEL`) stays as it is; what is learned is one linear map per pyramid part
(C x C, initialised as the identity, so epoch 0 *is* the untrained default), applied to each cell's GeM
vector before its L2 normalisation, and a weight per cell and per part (initialised as 1), which scale the
normalised cells and the parts (`vpr.learned.pool_cells`): a cell that mostly shows what changes between
visits (on Nordland, the ground beside the tracks) can count for less than one that shows the place.
The network is frozen, so each image's cell GeMs are computed once, with the same onnxruntime model
and preprocessing that indexing uses, and cached in the run folder; an epoch is then a few matrix
products per training tuple, and CPU training takes a minute or two after that extraction.

Trained with the weakly supervised ranking loss of NetVLAD (`training.loss`): the best potential
positive by current descriptor distance, hard negatives mined from a descriptor cache refreshed every
`cache_refresh` queries. Validated on a place-disjoint stretch of the route (`training.supervision`),
beside the untrained default (epoch 0); the best epoch by validation R@1 is kept.

The exported model (`export`) is the default model's ONNX file with the head's matrices and the run's
provenance in its `vpr` metadata: indexing, queries, the service and Milvus use it like the default.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from vpr.datasets import Dataset
from vpr.head import whiten
from vpr.log import logger

from . import whitening
from .cells import cell_cache, encoder_for
from .checkpoints import Checkpointed, load_optimizer, load_weights, run_file
from .fit import fit, validation_recall
from .gate import final, fusion_weight, gate, refuse_worse
from .loss import ranking_loss
from .supervision import Split, Supervision

MODEL_NAME = "lite0-gem-pyramid-v1-finetuned"


class PyramidHead(nn.Module):
    """Per-part cell GeMs [B, cells, C] -> unit descriptors [B, D]: vpr.learned.pool_cells in torch. The
    cells' and parts' weights are learned as logits (weight = exp(logit), 1 at initialisation)."""

    def __init__(self, parts: list[dict]):
        super().__init__()
        self.parts = parts
        self.maps = nn.ModuleList(nn.Linear(pt["channels"], pt["channels"], bias=False) for pt in parts)
        for m in self.maps:
            nn.init.eye_(m.weight)
        self.cell_logits = nn.ParameterList(
            nn.Parameter(torch.zeros(pt["grid"][0] * pt["grid"][1])) for pt in parts
        )
        self.part_logits = nn.Parameter(torch.zeros(len(parts)))
        self.scales = [math.sqrt(pt["weight"]) for pt in parts]

    def forward(self, cells: list[torch.Tensor]) -> torch.Tensor:
        pieces = []
        for i, (x, lin, scale) in enumerate(zip(cells, self.maps, self.scales)):
            y = F.normalize(lin(x), p=2, dim=-1) * torch.exp(self.cell_logits[i])[:, None]
            part = scale * torch.exp(self.part_logits[i])
            pieces.append(part * F.normalize(y.flatten(1), p=2, dim=1))
        return F.normalize(torch.cat(pieces, 1), p=2, dim=1)

    def load_state_dict(self, state: dict, strict: bool = True):
        """A checkpoint; one of a version before the cells' weights were learned has none: all 1."""
        state = dict(state)
        for i, logits in enumerate(self.cell_logits):
            state.setdefault(f"cell_logits.{i}", torch.zeros_like(logits))
        state.setdefault("part_logits", torch.zeros_like(self.part_logits))
        return super().load_state_dict(state, strict)

    def matrices(self) -> list[np.ndarray]:
        return [m.weight.detach().cpu().numpy().astype(np.float32) for m in self.maps]

    def weights(self) -> tuple[list[np.ndarray], np.ndarray]:
        """(each part's cell weights [cells], the parts' weights [parts]), as vpr.head.Head holds them."""
        cells = [torch.exp(w).detach().cpu().numpy().astype(np.float32) for w in self.cell_logits]
        return cells, torch.exp(self.part_logits).detach().cpu().numpy().astype(np.float32)


class PyramidRun(Checkpointed):
    """One fine-tuning run of the pyramid head, resumed from run_dir's state."""

    def __init__(self, dataset: Dataset, run_dir: Path, conf: dict, device: torch.device):
        self.conf, self.dir, self.device = conf, run_dir, device
        sup = Supervision.of(dataset, conf)
        self.split: Split = sup.split(conf["val_fraction"])
        self.miner = self.split.miner(conf)
        self.trainable = self.miner.trainable()
        self.split.check(dataset.name, len(self.trainable))
        logger.info(
            "fine-tuning the default descriptor on %r (%s): %s", dataset, device, self.split.describe()
        )
        self.enc = encoder_for(dataset)
        db = [im.path for im in dataset.database]
        qs = db if sup.self_query else [im.path for im in dataset.queries]
        need_db = np.union1d(self.split.train_db, self.split.val_db)
        need_q = np.union1d(self.split.train_q, self.split.val_q)
        paths = [db[i] for i in need_db] + ([] if sup.self_query else [qs[i] for i in need_q])
        cells = cell_cache(paths, self.enc, run_dir / "cells.npz")
        slot_db = {int(i): j for j, i in enumerate(need_db)}
        off = 0 if sup.self_query else len(need_db)
        slot_q = slot_db if sup.self_query else {int(i): off + j for j, i in enumerate(need_q)}

        def rows(slots) -> list[torch.Tensor]:
            return [torch.from_numpy(c[slots]).to(device) for c in cells]

        self.cells = {
            "db": rows([slot_db[int(i)] for i in self.split.train_db]),
            "q": rows([slot_q[int(i)] for i in self.split.train_q]),
            "val_db": rows([slot_db[int(i)] for i in self.split.val_db]),
            "val_q": rows([slot_q[int(i)] for i in self.split.val_q]),
        }
        self.val_pos = self.split.val_positives()
        self.val_self = self.split.val_selves()
        self.head = PyramidHead(self.enc.parts).to(device)
        self._resume()

    def describe(self, name: str, idx=None) -> torch.Tensor:
        cells = self.cells[name]
        return self.head(cells if idx is None else [c[idx] for c in cells])

    def _resume(self) -> None:
        resumed = self.load_state()
        self.opt = torch.optim.Adam(self.head.parameters(), lr=self.conf["lr"])
        opt_path = self.dir / "optimizer.pt"
        if resumed and opt_path.is_file():
            load_optimizer(self.opt, opt_path)
        if self.state["epoch"] == 0:
            r = self.validate()
            self.state["untrained"] = r
            self.state["best"] = {"epoch": 0, **r}
            self.state["history"].append(
                {"epoch": 0, "loss": None, "val_recall@1": r["recall@1"], "val_recall@5": r["recall@5"]}
            )
            self.state["history"][-1]["seconds"] = 0.0
            save_file(self.head.state_dict(), self.dir / "best.safetensors")
            logger.info(
                "untrained default: validation recall@1 %.3f, recall@5 %.3f", r["recall@1"], r["recall@5"]
            )

    def epoch(self, epoch: int) -> float:
        c, miner = self.conf, self.miner
        losses, order = [], self.epoch_rng(epoch).permutation(self.trainable)
        bs = step_size(c["queries_per_step"], len(order))
        db_cache = None
        bar = tqdm(total=len(order), desc=f"epoch {epoch + 1}", unit="query")
        for start in range(0, len(order), bs):
            batch = order[start : start + bs]
            if db_cache is None or needs_refresh_between(start, start + len(batch), c["cache_refresh"]):
                with torch.no_grad():
                    db_cache = self.describe("db").cpu().numpy()
            with torch.no_grad():
                dq = self.describe("q", batch).cpu().numpy()
            tuples = [
                (miner.best_positive(int(q), d, db_cache), miner.hard_negatives(int(q), d, db_cache))
                for q, d in zip(batch, dq)
            ]
            vq = self.describe("q", batch)
            vdb = self.describe("db", np.array([i for p, n in tuples for i in (p, *n.tolist())]))
            loss, at = 0.0, 0
            for j, (_, negs) in enumerate(tuples):
                n = 1 + len(negs)
                loss = loss + ranking_loss(vq[j], vdb[at : at + 1], vdb[at + 1 : at + n], c["margin"])
                at += n
            loss = loss / len(batch)
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            losses.append(float(loss.detach()))
            bar.update(len(batch))
        bar.close()
        return float(np.mean(losses))

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """R@1 / R@5 of the validation queries against the validation database."""
        xb = self.describe("val_db").cpu().numpy()
        return validation_recall(xb, self.describe("val_q").cpu().numpy(), self.val_pos, self.val_self)

    def trained(self):
        return self.head

    def save_extra(self) -> None:
        torch.save(self.opt.state_dict(), self.dir / "optimizer.pt")

    @torch.no_grad()
    def after_epochs(self) -> None:
        """The best epoch's descriptor whitened on the training pairs (training.whitening), the shrinkage
        chosen on validation; kept (whitening.npz, state["whitening"]) only when it validates better."""
        load_weights(self.head, self.dir / "best.safetensors")
        xdb, xq = (self.describe(k).cpu().numpy() for k in ("db", "q"))
        pairs = [(int(q), int(p)) for q in self.trainable for p in self.miner.positives[int(q)]]
        qa, pb = (np.array(v, np.int64) for v in zip(*pairs))
        vdb, vq = (self.describe(k).cpu().numpy() for k in ("val_db", "val_q"))
        best = self.state["best"]
        fits = whitening.fit(xq[qa] - xdb[pb], np.concatenate([xdb, xq]))
        results = {
            s: validation_recall(whiten(vdb, m, p), whiten(vq, m, p), self.val_pos, self.val_self)
            for s, (m, p) in fits.items()
        }

        def rank(r: dict) -> tuple[float, float]:
            return r["recall@1"], r["recall@5"]

        s = max(results, key=lambda k: rank(results[k]))  # the smallest shrinkage of equal recalls
        (mean, proj), r = fits[s], results[s]
        kept = rank(r) > rank(best)
        tried = {str(k): v["recall@1"] for k, v in results.items()}
        self.state["whitening"] = {"kept": kept, "shrinkage": s, "pairs": len(pairs), "tried": tried, **r}
        path = self.dir / "whitening.npz"
        if kept:
            np.savez(path, mean=mean, proj=proj)
        else:
            path.unlink(missing_ok=True)
        logger.info(
            "learned whitening on %d training pairs: validation recall@1 %.3f, recall@5 %.3f (shrinkage %g) "
            "against %.3f, %.3f without: %s",
            len(pairs),
            r["recall@1"],
            r["recall@5"],
            s,
            best["recall@1"],
            best["recall@5"],
            "kept" if kept else "not kept",
        )
        self.save_state()


@torch.no_grad()
def untrained_validation(dataset: Dataset, split: Split, run_dir: Path) -> dict[str, float]:
    """The untrained default descriptor's R@1 / R@5 on a run's validation split (what a NetVLAD run must
    beat to be worth indexing with)."""
    enc = encoder_for(dataset)
    db = [im.path for im in dataset.database]
    qs = db if split.sup.self_query else [im.path for im in dataset.queries]
    paths = [db[i] for i in split.val_db] + [qs[i] for i in split.val_q]
    cells = cell_cache(paths, enc, run_dir / "val_cells.npz")
    d = PyramidHead(enc.parts)([torch.from_numpy(c) for c in cells]).numpy()
    n = len(split.val_db)
    return validation_recall(d[:n], d[n:], split.val_positives(), split.val_selves())


MIN_STEPS = 24  # optimiser steps per epoch, whatever the size of the training set


def step_size(queries_per_step: int, trainable: int) -> int:
    """Queries per optimiser step: queries_per_step, made smaller (down to 4) on a small training set so
    that an epoch still takes MIN_STEPS steps (96 queries in batches of 32 made 3 steps an epoch)."""
    return max(4, min(queries_per_step, trainable // MIN_STEPS))


def needs_refresh_between(a: int, b: int, every: int) -> bool:
    """Whether a refresh point (a multiple of every) falls in the queries [a, b) of an epoch."""
    return (b - 1) // every > (a - 1) // every if a > 0 else True


def train(dataset: Dataset, run_dir: Path, conf: dict, device: torch.device) -> dict:
    """The epochs of a pyramid run (resumable, early stop); the final state."""
    run = PyramidRun(dataset, run_dir, conf, device)
    fit(run, conf)
    return {**run.state, "colour": run.enc.colour, "split": run.split.describe()}


def export(run_dir: Path, out: Path, force: bool = False) -> Path:
    """The default model's ONNX file with the run's best head and its provenance in the metadata.
    Refused (VprError naming both numbers) when the head validates no better than the untrained default,
    unless force."""
    import onnx

    from vpr.head import HEAD_KEY, Head, encode_head
    from vpr.models import DEFAULT_MODEL, default_model

    record = run_file(run_dir, "run.json", "conf", "head")
    state = run_file(run_dir, "state.json", "untrained")
    best, untrained = final(state), state["untrained"]
    refuse_worse(run_dir, state, force)
    head = PyramidHead(DEFAULT_MODEL["parts"])
    load_weights(head, run_dir / "best.safetensors")
    cells, parts = head.weights()
    learned = Head(head.matrices(), cell_weights=cells, part_weights=parts)
    white = state.get("whitening") or {}
    if white.get("kept"):
        with np.load(run_dir / "whitening.npz", allow_pickle=False) as z:
            learned = Head(learned.maps, z["mean"], z["proj"], cells, parts)
    provenance = {
        "training_set": record["dataset"],
        "training_images": len(record["trained_on"]),
        "epochs": state["epoch"],
        "best_epoch": best["epoch"],
        "validation": {"recall@1": best["recall@1"], "recall@5": best["recall@5"]},
        "untrained_validation": {k: untrained[k] for k in ("recall@1", "recall@5")},
        "whitening": {k: v for k, v in white.items() if k != "hits"} or None,
        "gate": gate(state),
        "split": record.get("split"),
        "options": record["conf"],
    }
    meta = {
        **DEFAULT_MODEL,
        "name": MODEL_NAME,
        "colour": bool(record.get("colour", True)),
        "fusion_weight": fusion_weight(best, untrained),
        "trained": True,
        "trained_on": record["trained_on"],
        "provenance": provenance,
    }
    proto = onnx.load(str(default_model()))
    del proto.metadata_props[:]
    proto.metadata_props.append(onnx.StringStringEntryProto(key="vpr", value=json.dumps(meta)))
    proto.metadata_props.append(onnx.StringStringEntryProto(key=HEAD_KEY, value=encode_head(learned)))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    onnx.save_model(proto, str(tmp), save_as_external_data=False)
    tmp.replace(out)
    logger.info(
        "exported the fine-tuned default descriptor (epoch %d of %s: validation R@1 %.3f against the "
        "untrained %.3f) to %s",
        best["epoch"],
        record["dataset"],
        best["recall@1"],
        untrained["recall@1"],
        out,
    )
    return out
