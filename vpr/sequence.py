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
    """The database side of sequence matching: its descriptors in traverse order; shared by every
    query stream (`stream()`), which holds only its own last L rows."""

    def __init__(self, db_vectors, db_order: np.ndarray, db_traverse: np.ndarray, conf=None, kind=None):
        """db_vectors [N, d] unit, or a list of arrays whose rows follow each other (an index's version
        and its live additions: never concatenated into a second copy); db_order: positions in traverse
        order; db_traverse [N]: traverse id; kind: the descriptor kind they are."""
        self.conf, self.kind = sequence_conf(conf), kind
        self.parts = [np.asarray(db_vectors)] if not isinstance(db_vectors, list) else db_vectors
        self.size = sum(len(p) for p in self.parts)
        self.order = db_order
        trav = np.asarray(db_traverse)[db_order]
        # ordered index of the first frame of each frame's traverse: nothing before it counts
        starts = np.r_[0, np.nonzero(trav[1:] != trav[:-1])[0] + 1]
        self.start = np.repeat(starts, np.diff(np.r_[starts, len(trav)]))

    def similarity(self, v: np.ndarray) -> np.ndarray:
        """[N] similarities of a query descriptor to the database frames, in position order."""
        v = np.asarray(v, np.float32)
        return np.concatenate([np.asarray(p, np.float32) @ v for p in self.parts])

    @classmethod
    def for_index(cls, index, kind: str | None = None, conf=None, images=None) -> SequenceMatcher:
        """The matcher of a loaded index (live additions included, each folder a traverse) on its
        learned descriptor, else VLAD; images: the index's images when the caller has them."""
        from .datasets import GeoImage

        images = images if images is not None else [GeoImage.from_row(r) for r in index.all_rows()]
        folders = {f: i for i, f in enumerate(sorted({str(im.path.parent) for im in images}))}
        traverse = np.array([folders[str(im.path.parent)] for im in images], np.int64)
        kind = kind or sequence_kind(index)
        parts = [index.view.vectors[kind], index.view.live_vectors[kind]]
        return cls(parts, traverse_order(images)[0], traverse, conf, kind)

    def stream(self, length: int | None = None) -> SequenceStream:
        """A query stream matching its last `length` frames (default: the matcher's)."""
        return SequenceStream(self, length)

    def score(self, rows: list[np.ndarray]) -> np.ndarray:
        """[N] sequence score in traverse order of the ordered database frames, rows newest last."""
        n = self.size
        best = np.full(n, -np.inf, np.float32)
        u = np.arange(n)
        for vel in self.conf.velocities:
            total, count = np.zeros(n, np.float32), np.zeros(n, np.float32)
            for k, row in enumerate(reversed(rows)):
                back = u - round(vel * k)
                ok = back >= self.start
                total[ok] += row[back[ok]]
                count[ok] += 1
            best = np.maximum(best, total / np.maximum(count, 1))
        return best


def sequence_kind(index) -> str:
    """The descriptor sequences are matched on: the learned one when the index has it."""
    return "learned" if "learned" in index.kinds else "vlad"


class SequenceStream:
    """One query traverse being matched: feed its frames in order (push/top), reset() between traverses.
    Holds the last L z-normalised similarity rows (L x N floats) and nothing else."""

    def __init__(self, matcher: SequenceMatcher, length: int | None = None):
        self.matcher = matcher
        self.length = sequence_conf({"length": length}).length if length else matcher.conf.length
        self.rows: list[np.ndarray] = []  # newest last
        self.frames = 0  # pushed since the last reset

    def reset(self) -> None:
        """A new query traverse begins: forget the frames before."""
        self.rows, self.frames = [], 0

    def push(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Add the next query frame's descriptor; (sequence score [N], positions [N]) in traverse order."""
        m = self.matcher
        s = m.similarity(v)[m.order]
        self.rows = [*self.rows, (s - s.mean()) / (s.std() + 1e-6)][-self.length :]
        self.frames += 1
        return m.score(self.rows), m.order

    def top(self, v: np.ndarray, k: int, dead: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """push(v), then the k best (scores, positions), ties by the lower position; positions where
        dead [N] is true (removed images) never answer."""
        from .search import top_k

        scores, pos = self.push(v)
        if dead is not None and dead.any():
            keep = ~dead[pos]
            scores, pos = scores[keep], pos[keep]
        return top_k(scores, pos, k)


def rank_sequences(index, kind: str, db_images, qims, descriptors, length: int, depth: int, encode_ms):
    """(ranked positions, top-1 score, latency ms) per query for `vpr eval --sequence`: each query with
    the length-1 frames before it in its traverse, on the global descriptor of this kind; removed images
    left out; a query's latency adds its own encoding (encode_ms)."""
    stream = SequenceMatcher.for_index(index, kind, {"length": length}, images=db_images).stream()
    dead = ~index.alive
    ranked, conf, latency = [None] * len(qims), [0.0] * len(qims), [0.0] * len(qims)
    previous = None
    for i in traverse_order(qims)[0].tolist():
        if str(qims[i].path.parent) != previous:  # a new query traverse: no frames before
            stream.reset()
            previous = str(qims[i].path.parent)
        t0 = time.perf_counter()
        s, pos = stream.top(descriptors[i][kind], depth, dead)
        ranked[i], conf[i] = pos, float(s[0]) if len(s) else -math.inf
        latency[i] = encode_ms[i] + (time.perf_counter() - t0) * 1e3
    return ranked, conf, latency


def answer_frame(retriever, stream: SequenceStream, image: np.ndarray, top_k: int) -> dict:
    """The next frame of a query sequence (`vpr query --sequence`, the service's sequence endpoints):
    its descriptor pushed onto the stream; the top_k database frames by sequence score (removed images
    left out), the best one's position, and timings."""
    index = retriever.index
    v, timings = retriever.describe(image, stream.matcher.kind)
    t0 = time.perf_counter()
    scores, pos = stream.top(v, top_k, ~index.alive)
    timings["sequence"] = (time.perf_counter() - t0) * 1e3
    matches = [
        {"id": r["id"], "name": r["name"], "lat": r["lat"], "lon": r["lon"], "score": round(float(s), 4)}
        for r, s in zip(index.rows(pos.tolist()), scores.tolist())
    ]
    best = matches[0] if matches else None
    return {
        "frame": stream.frames,
        "sequence_frames": len(stream.rows),
        "sequence_length": stream.length,
        "matches": matches,
        "position": None if best is None or best["lat"] is None else {"lat": best["lat"], "lon": best["lon"]},
        "index_version": index.version,
        "timings_ms": {k: round(t, 2) for k, t in timings.items()},
    }
