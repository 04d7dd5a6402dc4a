"""The epochs of a training run, shared by both heads (training.pyramid's PyramidRun, training.train's
NetVLAD Run): validation after each, the best kept, early stop, then what is fitted once (after_epochs)
and the verdict against the untrained default."""

from __future__ import annotations

import time

import numpy as np

from vpr.log import logger
from vpr.metrics import correct_at, recall_at_n

from .gate import describe_gate, final, gate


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
