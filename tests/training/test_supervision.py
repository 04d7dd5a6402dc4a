"""training.supervision: what each kind of training set supervises, and a validation split that shares no
place with training."""

from pathlib import Path

import numpy as np
import pytest

from training.conf import with_defaults
from training.supervision import Supervision
from vpr.datasets.base import Dataset, make_image
from vpr.errors import DatasetError

CONF = with_defaults({})


def _route(n: int, step_m: float = 5.0, queries: bool = True, angle: float = 0.6) -> Dataset:
    """A straight route of n places step_m apart (UTM), database and (shifted by 1 m) queries."""
    d = np.array([np.cos(angle), np.sin(angle)])

    def im(kind, i, off):
        east, north = 500000 + d * (i * step_m + off)
        return make_image(Path(f"{kind}/{i:04d}.jpg"), easting=east, northing=north, zone="33U")

    db = [im("db", i, 0.0) for i in range(n)]
    qs = [im("q", i, 1.0) for i in range(n)] if queries else []
    return Dataset("route", "csv", Path("."), db, qs)


def _far_apart(sup, a_db, a_q, b_db, b_q) -> float:
    """The smallest distance between any image of one side and any image of the other."""
    a = np.concatenate([sup.xb[a_db], sup.xq[a_q]])
    b = np.concatenate([sup.xb[b_db], sup.xq[b_q]])
    return float(np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min())


def test_the_validation_stretch_shares_no_place_with_training():
    sup = Supervision.of(_route(200), CONF)
    split = sup.split(0.2)
    assert len(split.val_q) == 40 and len(split.train_q) > 140
    # nothing used in training (queries, their positives and negatives) comes within a negative radius
    # of a validation query: validation measures places the model never saw
    gap = _far_apart(sup, split.train_db, split.train_q, [], split.val_q)
    assert gap > CONF["neg_radius_m"], gap
    miner = split.miner(CONF)
    used = set(np.concatenate([miner.positives[q] for q in range(len(split.train_q))]).tolist())
    used |= {int(n) for q in miner.trainable() for n in miner.negatives(q)}
    assert used <= set(range(len(split.train_db)))  # slots into the training database only
    # every validation query has its positives in the validation database
    assert all(len(p) for p in split.val_positives())
    split.check("route", len(miner.trainable()))


def test_a_single_traverse_is_its_own_query_set_and_no_frame_is_its_own_positive():
    ds = _route(120, step_m=4.0, queries=False)
    sup = Supervision.of(ds, CONF)
    assert sup.self_query and len(sup.xq) == 120
    split = sup.split(0.2)
    miner = split.miner(CONF)
    own = {int(q): int(i) for q, i in enumerate(split.train_q)}  # query slot -> dataset index
    for q, pos in enumerate(miner.positives):
        slots = set(pos.tolist())
        assert own[q] not in {int(split.train_db[s]) for s in slots}  # never itself
        assert slots  # the neighbouring frames within 10 m are
    assert (split.val_selves() >= 0).all() and all(len(p) for p in split.val_positives())


def test_place_labels_supervise_by_place_number_or_by_label():
    db = [make_image(Path(f"s/{i}.png"), place=str(i)) for i in range(100)]
    qs = [make_image(Path(f"w/{i}.png"), place=str(i)) for i in range(100)]
    sup = Supervision.of(Dataset("pairs", "places", Path("."), db, qs, 1), CONF)
    split = sup.split(0.2)
    miner = split.miner(CONF)
    q = 30
    assert [int(split.train_db[p]) for p in miner.positives[q]] == [29, 30, 31]  # +-pos_places
    negs = {int(split.train_db[n]) for n in miner.negatives(q)}
    assert 40 not in negs and 41 in negs  # beyond neg_places
    assert split.val_q.min() - split.train_q.max() > CONF["neg_places"]
    # labels without an order: the same label is a positive, every other label a negative
    names = ["gate", "tower", "chapel", "library", "hall"] * 8
    db = [make_image(Path(f"d/{i}.jpg"), place=n) for i, n in enumerate(names)]
    qs = [make_image(Path(f"q/{i}.jpg"), place=n) for i, n in enumerate(names)]
    sup = Supervision.of(Dataset("campus", "csv", Path("."), db, qs), CONF)
    miner = sup.split(0.2).miner(CONF)
    assert "same label" in sup.rule and all(len(p) for p in miner.positives)


def test_a_set_without_positions_or_labels_is_refused():
    db = [make_image(Path(f"d/{i}.jpg")) for i in range(30)]
    with pytest.raises(DatasetError, match="needs a position .* or a place label for every image"):
        Supervision.of(Dataset("plain", "exif", Path("."), db, []), CONF)
