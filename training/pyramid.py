"""Fine-tuning the default learned descriptor on the user's own places (`vpr train`, head `pyramid`).

The default descriptor (ImageNet EfficientNet-Lite0, a spatial GeM pyramid over three of its stages,
`vpr.models.DEFAULT_MODEL`) stays as it is; what is learned is one linear map per pyramid part
(C x C, initialised as the identity, so epoch 0 *is* the untrained default), applied to each cell's GeM
vector before its L2 normalisation (`vpr.learned.pool_cells`). The network is frozen, so each image's
cell GeMs are computed once, with the same onnxruntime model and preprocessing that indexing uses, and
cached in the run folder; an epoch is then a few matrix products per training tuple, and CPU training
takes a minute or two after that extraction.

Trained with the weakly supervised ranking loss of NetVLAD (`training.loss`): the best potential
positive by current descriptor distance, hard negatives mined from a descriptor cache refreshed every
`cache_refresh` queries. Validated on a place-disjoint stretch of the route (`training.supervision`),
beside the untrained default (epoch 0); the best epoch by validation R@1 is kept.

The exported model (`export`) is the default model's ONNX file with the head's matrices and the run's
provenance in its `vpr` metadata: indexing, queries, the service and Milvus use it like the default.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from vpr.datasets import Dataset
from vpr.errors import VprError
from vpr.log import logger
from vpr.metrics import correct_at, recall_at_n

from . import whitening
from .checkpoints import Checkpointed, load_weights, run_file
from .loss import ranking_loss
from .supervision import Split, Supervision

MODEL_NAME = "lite0-gem-pyramid-v1-finetuned"


class PyramidHead(nn.Module):
    """Per-part cell GeMs [B, cells, C] -> unit descriptors [B, D]: vpr.learned.pool_cells in torch."""

    def __init__(self, parts: list[dict]):
        super().__init__()
        self.parts = parts
        self.maps = nn.ModuleList(nn.Linear(pt["channels"], pt["channels"], bias=False) for pt in parts)
        for m in self.maps:
            nn.init.eye_(m.weight)
        self.scales = [math.sqrt(pt["weight"]) for pt in parts]

    def forward(self, cells: list[torch.Tensor]) -> torch.Tensor:
        pieces = []
        for x, lin, scale in zip(cells, self.maps, self.scales):
            y = F.normalize(lin(x), p=2, dim=-1).flatten(1)
            pieces.append(scale * F.normalize(y, p=2, dim=1))
        return F.normalize(torch.cat(pieces, 1), p=2, dim=1)

    def matrices(self) -> list[np.ndarray]:
        return [m.weight.detach().cpu().numpy().astype(np.float32) for m in self.maps]


def encoder_for(dataset: Dataset):
    """The untrained default model's encoder, in the colour mode an index of this database would use."""
    from vpr.index.build import grey_database
    from vpr.learned import LearnedEncoder
    from vpr.models import default_model

    enc = LearnedEncoder(default_model())
    enc.colour = enc.colour and not grey_database(dataset.database)
    return enc


def cell_cache(paths: list[Path], enc, cache: Path) -> list[np.ndarray]:
    """Each part's cell GeMs of every image, [N, cells, C] per part, computed once per run (cache)."""
    from vpr.images import read_image

    key = hashlib.sha256(json.dumps([[str(p) for p in paths], enc.meta, enc.colour]).encode()).hexdigest()
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"]) == key:
                return [z[f"part{i}"] for i in range(len(enc.parts))]
    partial = cache.with_name(f".{cache.name}.partial.npz")  # what an interrupted run had computed
    done: list[np.ndarray] = [np.zeros(0, np.float32)] * len(enc.parts)
    if partial.is_file():
        with np.load(partial, allow_pickle=False) as z:
            if str(z["key"]) == key:
                done = [z[f"part{i}"] for i in range(len(enc.parts))]
                logger.info(
                    "descriptor cells: %d of %d images from an interrupted run", len(done[0]), len(paths)
                )
    start = len(done[0]) if done[0].ndim > 1 else 0
    fresh: list[list[np.ndarray]] = [[] for _ in enc.parts]
    bar = tqdm(total=len(paths), initial=start, desc="descriptor cells", unit="image")
    for n, path in enumerate(paths[start:], start + 1):
        for i, c in enumerate(enc.cells(read_image(path))):
            fresh[i].append(c.astype(np.float32))
        bar.update(1)
        if n % CELLS_SAVED_EVERY == 0 or n == len(paths):
            done = [
                np.concatenate([d, np.stack(f)]) if d.ndim > 1 else np.stack(f) for d, f in zip(done, fresh)
            ]
            fresh = [[] for _ in enc.parts]
            _save_cells(partial if n < len(paths) else cache, key, done)
    bar.close()
    partial.unlink(missing_ok=True)
    return done


CELLS_SAVED_EVERY = 256  # images: an interrupted extraction loses at most this many


def _save_cells(path: Path, key: str, parts: list[np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, key=np.array(key), **{f"part{i}": a for i, a in enumerate(parts)})
    tmp.replace(path)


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
            self.opt.load_state_dict(torch.load(opt_path, weights_only=True))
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
        tried, chosen = {}, None
        for s, (mean, proj) in whitening.fit(xq[qa] - xdb[pb], np.concatenate([xdb, xq])).items():
            r = validation_recall(
                whitening.apply(vdb, mean, proj), whitening.apply(vq, mean, proj), self.val_pos, self.val_self
            )
            tried[str(s)] = r["recall@1"]
            if chosen is None or (r["recall@1"], r["recall@5"]) > (
                chosen[1]["recall@1"],
                chosen[1]["recall@5"],
            ):
                chosen = (s, r, mean, proj)
        s, r, mean, proj = chosen
        kept = (r["recall@1"], r["recall@5"]) > (best["recall@1"], best["recall@5"])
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


def validation_recall(xb: np.ndarray, xq: np.ndarray, positives, selves: np.ndarray) -> dict[str, float]:
    """R@1 / R@5 by exact cosine search of unit descriptors; selves: a query's own database slot (one
    traverse: a frame is not its own answer), -1 for none."""
    sims = xq @ xb.T
    for j, own in enumerate(selves):
        if own >= 0:
            sims[j, own] = -np.inf
    ranked = np.argsort(-sims, axis=1, kind="stable")[:, : min(5, xb.shape[0])]
    r = recall_at_n(list(ranked), positives, (1, 5))
    # each query's top answer right or not: the export gate compares two models query by query
    hits = correct_at(list(ranked), positives)[:, 0].astype(int).tolist() if len(ranked) else []
    return {"recall@1": float(r[1]), "recall@5": float(r[5]), "hits": hits}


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


def fit(run, conf: dict) -> None:
    """The epochs of a run (PyramidRun, or train.Run for NetVLAD) from its state's epoch: validation
    R@1 / R@5 beside the untrained default's after each, the best kept, early stop; then the verdict."""
    stale = 0
    u = run.state["untrained"]
    for epoch in range(run.state["epoch"], conf["epochs"]):
        t0 = time.perf_counter()
        loss = run.epoch(epoch)
        r = run.validate()
        logger.info(
            "epoch %d: loss %.4f, validation recall@1 %.3f, recall@5 %.3f (untrained default %.3f, %.3f)",
            epoch + 1,
            loss,
            r["recall@1"],
            r["recall@5"],
            u["recall@1"],
            u["recall@5"],
        )
        stale = 0 if run.checkpoint(epoch + 1, loss, r, time.perf_counter() - t0) else stale + 1
        if stale >= conf["patience"]:
            logger.info("early stopping: no validation gain for %d epochs", stale)
            break
    run.save_state()
    run.after_epochs()
    best = final(run.state)
    g = gate(run.state)
    verdict = (
        f"better than the untrained default ({describe_gate(g)})"
        if g["passed"]
        else f"NOT better than the untrained default beyond chance ({describe_gate(g)}): keep the default "
        "(vpr export refuses this model)"
    )
    logger.info(
        "best epoch %d%s: validation recall@1 %.3f, recall@5 %.3f, %s (%.3f, %.3f)",
        best["epoch"],
        ", whitened" if best.get("whitened") else "",
        best["recall@1"],
        best["recall@5"],
        verdict,
        u["recall@1"],
        u["recall@5"],
    )


GATE_P = 0.15  # the export gate: a gain over the default that chance alone gives less often than this


def final(state: dict) -> dict:
    """The validation result of the model a run exports: the best epoch, whitened when the whitening
    was kept."""
    w = state.get("whitening") or {}
    if not w.get("kept"):
        return state["best"]
    return {**state["best"], **{k: w[k] for k in ("recall@1", "recall@5", "hits")}, "whitened": True}


def gate(state: dict) -> dict:
    """Whether a run's best epoch is better than the untrained default on validation beyond what chance
    gives ({"passed", "fixed", "broken", "p"}): the queries it answers right that the default got wrong
    (fixed) against the reverse (broken), by a one-sided sign test. The best epoch was chosen on these
    same queries, so a gain of one or two queries is not evidence (the noise the selection lets through);
    a run of an older version without per-query answers is judged by its R@1, then R@5."""
    best, u = final(state), state["untrained"]
    if best["epoch"] == 0 and not best.get("whitened"):  # epoch 0 of the pyramid head is the default itself
        return {"passed": False, "fixed": 0, "broken": 0, "p": 1.0}
    if "hits" not in best or "hits" not in u or len(best["hits"]) != len(u["hits"]):
        passed = (best["recall@1"], best["recall@5"]) > (u["recall@1"], u["recall@5"])
        return {"passed": passed, "fixed": None, "broken": None, "p": None}
    from scipy.stats import binomtest

    b, d = np.asarray(best["hits"], bool), np.asarray(u["hits"], bool)
    fixed, broken = int((b & ~d).sum()), int((~b & d).sum())
    p = binomtest(fixed, fixed + broken, 0.5, alternative="greater").pvalue if fixed + broken else 1.0
    return {
        "passed": bool(fixed > broken and p < GATE_P),
        "fixed": fixed,
        "broken": broken,
        "p": round(float(p), 4),
    }


MAX_FUSION_WEIGHT = 10.0


def fusion_weight(best: dict, untrained: dict) -> float:
    """The weight of a trained model's stream in `fused` (the untrained default's is 1): the odds of its
    validation top answer being right over the untrained default's odds, from 1 to MAX_FUSION_WEIGHT.
    On Nordland 0.760 against 0.402 validation R@1 gives 4.7, where fusion with the untrained BoVW and
    VLAD streams no longer costs the trained descriptor an answer (at weight 1 it cost 3 of 894)."""

    def odds(r: float) -> float:
        return min(max(r, 1e-3), 1 - 1e-3) / (1 - min(max(r, 1e-3), 1 - 1e-3))

    w = odds(best["recall@1"]) / odds(untrained["recall@1"])
    return round(float(min(max(w, 1.0), MAX_FUSION_WEIGHT)), 3)


def describe_gate(g: dict) -> str:
    """The gate's evidence in words, for the log and the refusal."""
    if g["p"] is None or g["fixed"] is None:
        return "by R@1, then R@5"
    return (
        f"it answers {g['fixed']} validation queries right that the default got wrong and {g['broken']} "
        f"the other way (sign test p = {g['p']:.3f}; the gate asks p < {GATE_P:g})"
    )


def refuse_worse(run_dir: Path, state: dict, force: bool) -> None:
    """VprError naming both numbers when a run's best model is no better than the untrained default
    beyond chance (gate)."""
    best, u = final(state), state["untrained"]
    g = gate(state)
    if force or g["passed"]:
        return
    raise VprError(
        f"{run_dir}: the trained model's validation R@1 {best['recall@1']:.3f} (R@5 {best['recall@5']:.3f}, "
        f"epoch {best['epoch']}) is no better than the untrained default's {u['recall@1']:.3f} "
        f"({u['recall@5']:.3f}) beyond chance ({describe_gate(g)}): the default index is as good; "
        "--force exports it anyway"
    )


def export(run_dir: Path, out: Path, force: bool = False) -> Path:
    """The default model's ONNX file with the run's best head and its provenance in the metadata.
    Refused (VprError naming both numbers) when the head validates no better than the untrained default,
    unless force."""
    import onnx

    from vpr.learned import HEAD_KEY, Head, encode_head
    from vpr.models import DEFAULT_MODEL, default_model

    record = run_file(run_dir, "run.json", "conf", "head")
    state = run_file(run_dir, "state.json", "untrained")
    best, untrained = final(state), state["untrained"]
    refuse_worse(run_dir, state, force)
    head = PyramidHead(DEFAULT_MODEL["parts"])
    load_weights(head, run_dir / "best.safetensors")
    learned = Head(head.matrices())
    white = state.get("whitening") or {}
    if white.get("kept"):
        with np.load(run_dir / "whitening.npz", allow_pickle=False) as z:
            learned = Head(learned.maps, z["mean"], z["proj"])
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
