"""Sequence place recognition: match a query frame together with the frames before it in its traverse
against runs of database frames in their traverse's order (SeqSLAM, Milford and Wyeth, ICRA 2012).

Order: images are grouped into traverses (their folder) and ordered within one by timestamp, else by the
frame number their file name ends with, else by file name. Similarities of the global descriptor are
z-normalised per query frame over the whole database (the local contrast normalisation that makes a
winter frame's few strong similarities count like a summer frame's), and a database frame j is scored
by the mean normalised similarity of query frame i-k to the database frame k*v steps before j, for k <
L, maximised over the velocities v. Only the last L rows of similarities are held (L x N floats): no
all-pairs matrix, so it scales to 100,000+ images.
"""

from __future__ import annotations

import math
import re
import time
from types import SimpleNamespace

import numpy as np

from .registry import merge_conf

# velocities: database frames per query frame; 0.5-2 covers a query driven at half to double speed
default_conf = {"length": 10, "velocities": [0.5, 0.71, 1.0, 1.41, 2.0]}


def sequence_conf(conf: dict | None = None) -> SimpleNamespace:
    c = merge_conf(default_conf, conf, "sequence")
    from .errors import ConfigError

    if not (isinstance(c.length, int) and c.length >= 1):
        raise ConfigError(f"sequence length must be an integer >= 1, got {c.length!r}")
    if not c.velocities or any(not (isinstance(v, (int, float)) and v > 0) for v in c.velocities):
        raise ConfigError(f"sequence velocities must be positive numbers, got {c.velocities!r}")
    return c


def _frame_number(stem: str) -> int | None:
    """The frame number of a file name: the last number in it; for a benchmark @UTM@ name, its
    pano_id field's (the other fields are coordinates and angles)."""
    if stem.startswith("@"):
        fields = stem.split("@")
        stem = fields[7] if len(fields) > 7 else ""
    m = re.search(r"(\d+)\D*$", stem)
    return int(m.group(1)) if m else None


def traverse_order(images) -> tuple[np.ndarray, str]:
    """(positions of images in traverse order: traverse by traverse, frames in order; how they were
    ordered). A traverse is the folder its images are in."""
    if not images:
        return np.zeros(0, np.int64), "empty"
    stamps = [im.timestamp for im in images]
    frames = [_frame_number(im.path.stem) for im in images]
    if all(s not in (None, "") for s in stamps):
        how, key = "timestamp", lambda i: (str(images[i].path.parent), str(stamps[i]), images[i].path.name)
    elif all(f is not None for f in frames):
        how, key = "frame number", lambda i: (str(images[i].path.parent), frames[i], images[i].path.name)
    else:
        how, key = "file name", lambda i: (str(images[i].path.parent), images[i].path.name)
    return np.array(sorted(range(len(images)), key=key), np.int64), how


class SequenceMatcher:
    """Scores database frames for a stream of query frames (feed them in their traverse's order)."""

    def __init__(self, db_vectors: np.ndarray, db_order: np.ndarray, db_traverse: np.ndarray, conf=None):
        """db_vectors [N, d] unit; db_order: positions in traverse order; db_traverse [N]: traverse id."""
        self.conf = sequence_conf(conf)
        self.db = np.asarray(db_vectors, np.float32)  # not reordered: no second copy of the database
        self.order = db_order
        trav = np.asarray(db_traverse)[db_order]
        # ordered index of the first frame of each frame's traverse: nothing before it counts
        starts = np.r_[0, np.nonzero(trav[1:] != trav[:-1])[0] + 1]
        self.start = np.repeat(starts, np.diff(np.r_[starts, len(trav)]))
        self.rows: list[np.ndarray] = []  # z-normalised similarities of the last frames, newest last

    def reset(self) -> None:
        """A new query traverse begins: forget the frames before."""
        self.rows = []

    def push(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Add the next query frame's descriptor; (sequence score [N], positions [N]) in traverse order."""
        s = (self.db @ np.asarray(v, np.float32))[self.order]
        self.rows = [*self.rows, (s - s.mean()) / (s.std() + 1e-6)][-self.conf.length :]
        n = len(self.db)
        best = np.full(n, -np.inf, np.float32)
        u = np.arange(n)
        for vel in self.conf.velocities:
            total, count = np.zeros(n, np.float32), np.zeros(n, np.float32)
            for k, row in enumerate(reversed(self.rows)):
                back = u - round(vel * k)
                ok = back >= self.start
                total[ok] += row[back[ok]]
                count[ok] += 1
            best = np.maximum(best, total / np.maximum(count, 1))
        return best, self.order

    def top(self, v: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """push(v), then the k best (scores, positions), ties by the lower position."""
        from .search import top_k

        scores, pos = self.push(v)
        return top_k(scores, pos, k)


def rank_sequences(
    index, kind: str, db_images, qims, descriptors, length: int, depth: int, encode_ms: list[float]
):
    """(ranked positions, top-1 score, latency ms) per query for `vpr eval --sequence`: each query with
    the length-1 frames before it in its traverse, on the global descriptor of this kind; removed images
    left out; a query's latency adds its own encoding (encode_ms)."""
    folders = {f: i for i, f in enumerate(sorted({str(im.path.parent) for im in db_images}))}
    db_traverse = np.array([folders[str(im.path.parent)] for im in db_images])
    matcher = SequenceMatcher(
        index.vectors(kind), traverse_order(db_images)[0], db_traverse, {"length": length}
    )
    dead = ~index.alive
    ranked, conf, latency = [None] * len(qims), [0.0] * len(qims), [0.0] * len(qims)
    previous = None
    for i in traverse_order(qims)[0].tolist():
        if str(qims[i].path.parent) != previous:  # a new query traverse: no frames before
            matcher.reset()
            previous = str(qims[i].path.parent)
        t0 = time.perf_counter()
        s, pos = matcher.top(descriptors[i][kind], depth + int(dead.sum()))
        keep = ~dead[pos]
        ranked[i], conf[i] = pos[keep][:depth], float(s[keep][0]) if keep.any() else -math.inf
        latency[i] = encode_ms[i] + (time.perf_counter() - t0) * 1e3
    return ranked, conf, latency
