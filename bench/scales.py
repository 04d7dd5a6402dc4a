"""`python -m bench.run scales`: the default learned descriptor (ImageNet EfficientNet-Lite0, its GeM
pyramid) with the database and the queries at another longer side, and at two sides at once (the two
unit descriptors summed and normalised), on the real sets of `bench.run quality --swapped`. The
learned descriptor alone, exact search (the `learned` method without re-ranking), so only the input
size changes; and what the network costs per image at each side."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.datasets.base import ground_truth
from vpr.images import read_image
from vpr.index.models import grey_database
from vpr.learned import LearnedEncoder
from vpr.models import DEFAULT_MODEL, default_model
from vpr.vlad import l2n

from . import results
from .quality import dev_sets, swapped_sets

SIDES = (224, 320, 480, 640)
PAIRS = ((224, 320), (320, 480), (320, 640))


def describe_at(enc: LearnedEncoder, images: list[np.ndarray], side: int) -> tuple[np.ndarray, float]:
    """(unit descriptors of images at a longer side, the network's ms per image)."""
    enc.long_side = side
    t0 = time.perf_counter()
    out = enc(images)
    return out, (time.perf_counter() - t0) * 1e3 / max(len(images), 1)


def scales_set(ds, radius_m: float, sides, pairs) -> tuple[dict, dict]:
    """({column: recall cell}, {side: ms per image}) of one set."""
    gt = ground_truth(ds, radius_m)
    asked = [i for i, g in enumerate(gt) if len(g)]
    colour = not grey_database(ds.database)
    db = [read_image(im.path) for im in ds.database]
    qs = [read_image(ds.queries[i].path) for i in asked]
    enc = LearnedEncoder(default_model(), colour=colour)  # one session, its side changed per run
    found, ms = {}, {}
    for side in tqdm(sides, desc=ds.name, unit="side"):
        both, ms[side] = describe_at(enc, db + qs, side)
        found[side] = (both[: len(db)], both[len(db) :])

    def cell(xdb: np.ndarray, xq: np.ndarray) -> dict:
        top = np.argmax(xq @ xdb.T, axis=1)
        hits = sum(int(t in gt[i]) for t, i in zip(top.tolist(), asked))
        return results.recall_cell(hits / max(len(asked), 1), len(asked))

    cells = {column(s): cell(*found[s]) for s in sides}
    for a, b in pairs:
        both = [l2n(found[a][k] + found[b][k]) for k in (0, 1)]
        cells[f"{a} + {b}"] = cell(*both)
    return cells, ms


def column(side: int) -> str:
    return f"{side} (default)" if side == DEFAULT_MODEL["long_side"] else str(side)


def bench_scales(args) -> dict:
    sides = tuple(int(s) for s in args.sides.split(","))
    pairs = tuple(p for p in PAIRS if set(p) <= set(sides))
    sets = dev_sets(Path(args.data))
    sets.update(swapped_sets(sets))
    rows, costs = {}, {}
    for ds, radius in sets.values():
        rows[ds.name], costs[ds.name] = scales_set(ds, radius, sides, pairs)
    cols = [column(s) for s in sides] + [f"{a} + {b}" for a, b in pairs]
    shown = [n for n in costs if n in ("fordham_places", "nordland_dev (2nd half)")]
    per = "; ".join(f"{s} px: " + " / ".join(f"{costs[n][s]:.0f}" for n in shown) for s in sides)
    legend = (
        "`learned` alone, exact search, the database and the queries at each longer side (A + B: both "
        f"sides, the two descriptors summed). The network's ms per image ({' / '.join(shown)}, one image a "
        f"run on every core): {per}. "
    )
    table = {"columns": cols, "rows": rows, "legend": legend}
    if getattr(args, "results", None):
        path = results.save(args.results, table)
        print(path.with_suffix(".md").read_text() + f"wrote {path}")
    else:
        print(results.render(results.record("scales", table)))
    return rows
