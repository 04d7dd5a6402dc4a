"""What a training set says about which images show the same place, and the split that validates it.

Weak supervision comes from what the user's data has, one of:
- positions (GPS, UTM: EXIF folders, CSV manifests, benchmark roots): potential positives within
  `pos_radius_m`, definite negatives beyond `neg_radius_m`;
- numeric place labels (folder pairs whose files are numbered alike, e.g. one frame per place along a
  route): positives within `pos_places` labels, negatives beyond `neg_places`;
- other place labels: the same label is a positive, any other a negative.

A set without separate queries (one walk or drive) is its own query set: each frame's positives are the
other frames near it, never the frame itself.

The validation split is a contiguous stretch at one end of the route (along the place number, or the
principal axis of the positions), so that it shares no place with training: its queries and database
images lie beyond a buffer of one negative radius from every training image, and none of them is a
positive or a negative of a training query.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpr.datasets import Dataset
from vpr.datasets.base import _place_number, coords
from vpr.errors import DatasetError
from vpr.geo import metric_coords

from .mining import GPSMiner

MIN_TRAIN_QUERIES = 20  # training queries with a positive and a negative
MIN_VAL_QUERIES = 5  # validation queries with a positive


@dataclass
class Supervision:
    """Coordinates of every database image (xb) and query (xq) in one space where the radii apply."""

    xb: np.ndarray
    xq: np.ndarray
    pos_r: float
    neg_r: float
    axis_b: np.ndarray  # where each image lies along the route (for the split)
    axis_q: np.ndarray
    self_query: bool  # the queries are the database images (one traverse)
    rule: str  # said in the log

    @classmethod
    def of(cls, dataset: Dataset, conf: dict) -> Supervision:
        db = dataset.database
        self_query = not dataset.queries
        qs = db if self_query else dataset.queries
        images = db + ([] if self_query else qs)
        if images and all(im.has_position for im in images):
            x = _metric(images)  # one coordinate frame for both sides
            xb, xq = x[: len(db)], (x[: len(db)] if self_query else x[len(db) :])
            axis = _principal_axis(np.concatenate([xb, xq]))
            rule = (
                f"positions: positives within {conf['pos_radius_m']:g} m, "
                f"negatives beyond {conf['neg_radius_m']:g} m"
            )
            return cls(
                xb, xq, conf["pos_radius_m"], conf["neg_radius_m"], xb @ axis, xq @ axis, self_query, rule
            )
        if images and all(im.place is not None for im in images):
            numbers = [_place_number(im.place) for im in images]
            if all(n is not None for n in numbers):
                nb, nq = np.array(numbers[: len(db)]), np.array(numbers[len(db) :] or numbers[: len(db)])
                pos_r, neg_r = conf["pos_places"] + 0.5, conf["neg_places"] + 0.5
                rule = f"place numbers: positives within +-{conf['pos_places']}, negatives beyond {conf['neg_places']}"
            else:  # labels without an order: one point per label, far apart
                labels = sorted({im.place for im in images})
                where = {lab: 10.0 * i for i, lab in enumerate(labels)}
                nb = np.array([where[im.place] for im in db])
                nq = np.array([where[im.place] for im in qs])
                pos_r, neg_r, rule = 0.5, 1.0, "place labels: the same label is a positive, others negatives"
            pad = np.zeros
            return cls(
                np.stack([nb, pad(len(nb))], 1),
                np.stack([nq, pad(len(nq))], 1),
                pos_r,
                neg_r,
                nb,
                nq,
                self_query,
                rule,
            )
        raise DatasetError(
            f"{dataset.name}: training needs a position (GPS/UTM) or a place label for every image"
        )

    def split(self, val_fraction: float) -> Split:
        """The contiguous validation stretch at the far end of the route and the training part before
        it, a buffer of one negative radius between them."""
        order = np.sort(self.axis_q)
        n_val = max(1, round(len(order) * val_fraction))
        start = order[len(order) - n_val]
        val_q = np.nonzero(self.axis_q >= start)[0]
        val_db = np.nonzero(self.axis_b >= start - self.pos_r)[0]
        train_q = np.nonzero(self.axis_q < start - self.neg_r)[0]
        train_db = np.nonzero(self.axis_b < start - self.neg_r)[0]
        return Split(self, train_db, train_q, val_db, val_q)


@dataclass
class Split:
    """Index arrays into the dataset's database (db) and queries (q) for training and validation."""

    sup: Supervision
    train_db: np.ndarray
    train_q: np.ndarray
    val_db: np.ndarray
    val_q: np.ndarray

    def miner(self, conf: dict) -> GPSMiner:
        """The hard-negative miner of the training queries over the training database (slots into those)."""
        s = self.sup
        return GPSMiner(
            s.xb[self.train_db],
            s.xq[self.train_q],
            s.pos_r,
            s.neg_r,
            conf["num_candidates"],
            conf["num_hard"],
            conf["seed"],
            exclude=self._selves(self.train_db, self.train_q),
        )

    def val_positives(self) -> list[np.ndarray]:
        """Positives of each validation query among the validation database (slots into val_db)."""
        s = self.sup
        miner = GPSMiner(
            s.xb[self.val_db],
            s.xq[self.val_q],
            s.pos_r,
            s.neg_r,
            exclude=self._selves(self.val_db, self.val_q),
        )
        return miner.positives

    def val_selves(self) -> np.ndarray:
        """For each validation query, its own slot in the validation database (one traverse), else -1."""
        return self._selves(self.val_db, self.val_q)

    def _selves(self, db: np.ndarray, q: np.ndarray) -> np.ndarray:
        if not self.sup.self_query:
            return np.full(len(q), -1, np.int64)
        slot = {int(i): j for j, i in enumerate(db)}
        return np.array([slot.get(int(i), -1) for i in q], np.int64)

    def check(self, name: str, trainable: int) -> None:
        """DatasetError, saying how much is needed, when the set is too small to train and validate on."""
        has_pos = sum(len(p) > 0 for p in self.val_positives())
        if trainable < MIN_TRAIN_QUERIES or has_pos < MIN_VAL_QUERIES:
            raise DatasetError(
                f"{name}: too small to train on: {trainable} training queries with a positive and a "
                f"negative (needs {MIN_TRAIN_QUERIES}) and {has_pos} validation queries with a positive "
                f"(needs {MIN_VAL_QUERIES}); at least ~{MIN_TRAIN_QUERIES + 2 * MIN_VAL_QUERIES + 5} places "
                "along the route"
            )

    def describe(self) -> str:
        return (
            f"{len(self.train_q)} training queries over {len(self.train_db)} database images; validation: "
            f"{len(self.val_q)} queries over {len(self.val_db)} database images at the far end of the "
            f"route ({self.sup.rule})"
        )


def _metric(images) -> np.ndarray:
    c = coords(images)
    return metric_coords(c["lat"], c["lon"], c["east"], c["north"], c["zones"])


def _principal_axis(x: np.ndarray) -> np.ndarray:
    """The unit direction along which positions spread most (a route's direction), sign-fixed."""
    centred = x - x.mean(0)
    if len(x) < 2 or not np.any(centred):
        return np.array([1.0, 0.0])
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axis = vt[0]
    return axis if axis[np.argmax(np.abs(axis))] > 0 else -axis
