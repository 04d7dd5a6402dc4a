"""A loaded index: its version, its live additions and removals, and what reads and writes them.

The parts, each its own object: the immutable `Version` (vpr.index.version: arrays, codebooks, models,
checked against the manifest), the `LiveSegment` (vpr.index.live: the log replayed in memory), the
`IdMap` (vpr.index.idmap: positions, ids, positions' latlon and alive flags), the `Searcher`
(vpr.index.searcher: the backend and the exact reference) and the `Writer` (vpr.index.writer: durable
changes and the ids handed out). `Index` composes them and owns the one lock (`lock`, vpr.index.rwlock)
that every reader and writer of it takes: a change is applied to every part under it, so a query never
sees the parts disagree. Everything that leaves the index (answers, reports, the service) names images
by id.
"""

from __future__ import annotations

import itertools
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Self

import numpy as np

from ..backends import get_backend
from ..log import logger
from ..search import Prior, SearchView
from . import store
from .idmap import IdMap
from .live import LiveSegment
from .record import NO_XFEAT, ImageFeatures
from .rwlock import RWLock
from .searcher import Searcher
from .version import Version
from .wal import LiveLog
from .writer import Writer

LIVE_CACHE = 256  # additions whose local features are kept in memory once read (~0.2 MB each)


class Index:
    """Everything a query needs, loaded from one verified version directory (+ its live log). lock: the
    lock of the index this one replaces (a compaction's new version), so both are guarded by one."""

    def __init__(
        self,
        index_dir: Path,
        version_dir: Path,
        manifest: dict,
        live: bool = True,
        lock: RWLock | None = None,
    ):
        self.root = index_dir
        self._root = Path(index_dir).resolve()  # what the paths of the index's own files are relative to
        self.lock = lock or RWLock()
        self.base = base = Version(version_dir, manifest)
        # the version's parts, read where they are used (the version never changes once loaded)
        self.dir, self.manifest, self.conf, self.version = base.dir, manifest, base.conf, base.name
        # re-ranking's null measured on the version's images when it was built (vpr.calibrate)
        self.calibration: dict | None = manifest.get("calibration")
        self.images, self.books, self.ivf, self.local = base.images, base.books, base.ivf, base.local
        self.encoders, self.xfeat, self.scene, self.extractor = (
            base.encoders,
            base.xfeat,
            base.scene,
            base.extractor,
        )
        self.num_base = len(base)
        self.replaced_by: Index | None = None  # the version a compaction swapped in: it takes the writes
        self._cache: OrderedDict[int, ImageFeatures] = OrderedDict()  # additions' features read lately
        self._cache_lock = threading.Lock()
        # sequence numbers go on from the last folded one, so a change logged after compaction is replayed
        self.live = LiveSegment(
            kinds=tuple(base.vectors), vocab=len(self.ivf.idf), seq=int(manifest.get("folded_seq", 0))
        )
        self.log = LiveLog(index_dir, manifest.get("folded_seq", 0))
        self.ids = IdMap(self.images, self.live.removed)
        self.writer = Writer(self.log, manifest, self.ids, self.live)
        self.view = SearchView(index_dir, version_dir, self.conf, base.vectors, self.ivf, self.ids.pos_of_ids)
        self._idf = np.asarray(self.ivf.idf)
        if live:
            for op in self.log.replay():
                self._apply(op)
            self.writer.check_strays()
        self._publish()
        section = manifest.get("backend", {"name": "faiss"})
        self.search = Searcher(self.view, get_backend(section["name"])(self.view, section))
        if live:
            try:
                self.backend.sync()
            except BaseException:
                self.search.close()
                raise

    @property
    def backend(self):
        return self.search.backend

    @property
    def learned(self):
        """The learned kind's encoder (what the tie-break, sequences and loops use), None without one."""
        return self.encoders.get("learned")

    def encoder_options(self, kind: str) -> dict | None:
        return self.base.encoder_options(kind)

    @classmethod
    def load(
        cls, path: str | Path, verify: bool = True, live: bool = True, lock: RWLock | None = None
    ) -> Index:
        """Load the live version of an index directory (or a version directory) after checking its files."""
        version_dir = store.current_version(Path(path))
        manifest = store.load_manifest(version_dir, verify=verify)
        root = Path(path) if (Path(path) / "CURRENT").is_file() else version_dir.parent
        index = cls(root, version_dir, manifest, live, lock)
        logger.info(
            "loaded index %s (%d images, %d added, %d removed, %d BoVW words, VLAD %d-d, search: %s) from %s",
            index.version,
            index.num_base,
            index.num_added,
            len(index.live.removed),
            index.books.bovw.size,
            index.view.vectors["vlad"].shape[1],
            index.backend.describe(),
            version_dir,
        )
        missing, checked, example = index.missing_files()
        if missing:
            logger.warning(
                "%d of %d image files checked are missing (e.g. %s): was the dataset moved? Queries still "
                "work; thumbnails and `vpr query --show` need the files",
                missing,
                checked,
                example,
            )
        return index

    def missing_files(self, sample: int = 200) -> tuple[int, int, str | None]:
        """(missing, checked, an example) over up to `sample` image files spread across the index."""
        n = self.num_base + len(self.live.rows)
        positions = np.unique(np.linspace(0, n - 1, min(n, sample)).astype(int)) if n else []
        missing = [
            r["path"]
            for r in self.rows([int(p) for p in positions])
            if r["path"] and not Path(r["path"]).is_file()
        ]
        return len(missing), len(positions), missing[0] if missing else None

    # --- the parts, kept in step ------------------------------------------------------------------
    def _apply(self, op: dict, features: ImageFeatures | None = None) -> None:
        """One operation into the live segment, the id map and the search view; an addition's features
        are read from its file unless given. Under the write lock (or while loading, before anyone sees
        this index)."""
        if op["op"] == "add" and features is None:
            features = self.log.load_features(op["id"])
        self.live.apply(op, features, self._idf, self.ivf.sqrt_tf)
        self.ids.apply(op)
        self._publish()

    def _publish(self) -> None:
        """The view a backend reads, pointed at the current buffers (views, no copies)."""
        v = self.view
        v.latlon, v.alive = self.ids.latlon, self.ids.alive
        v.live_vectors = {kind: self.live.matrix(kind, x.shape[1]) for kind, x in v.vectors.items()}
        v.live_bovw = self.live.bovw
        v.live_ids = self.ids.live_ids
        v.removed = self.live.removed

    def close(self) -> None:
        """Release the backend's connections (a Milvus Lite folder becomes free for another process)."""
        self.search.close()
        self.base.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- what it holds ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.alive.sum())

    @property
    def latlon(self) -> np.ndarray:
        return self.ids.latlon

    @property
    def alive(self) -> np.ndarray:
        return self.ids.alive

    @property
    def has_positions(self) -> bool:
        return self.ids.has_positions

    @property
    def num_added(self) -> int:
        """Live additions since the version was built (removed ones included)."""
        return len(self.live.rows)

    @property
    def kinds(self) -> list[str]:
        """The global descriptor kinds the index holds (vlad, then its model kinds: vpr.kinds)."""
        return self.view.kinds()

    def pos_of(self, image_id: int) -> int | None:
        return self.ids.pos_of(image_id)

    def pos_of_ids(self, ids: np.ndarray) -> np.ndarray:
        return self.ids.pos_of_ids(ids)

    def ids_of(self, positions) -> np.ndarray:
        return self.ids.ids_of(positions)

    def is_added(self, image_id: int) -> bool:
        return self.ids.is_added(image_id)

    def next_id(self) -> int:
        return self.writer.next_id()

    def map_points(self, limit: int) -> list[list]:
        with self.lock.read():
            return self.ids.map_points(limit)

    def row(self, pos: int) -> dict:
        return self._resolved(
            self.images[pos] if pos < self.num_base else self.live.rows[pos - self.num_base]
        )

    def rows(self, positions: list[int], resolve: bool = True) -> list[dict]:
        """The metadata rows of many positions (one SQLite query for the version's); resolve False: the
        paths of the index's own files as stored (relative to the index folder), for writing."""
        base = iter(self.images.rows([p for p in positions if p < self.num_base]))
        out = [next(base) if p < self.num_base else self.live.rows[p - self.num_base] for p in positions]
        return [self._resolved(r) for r in out] if resolve else [self._stored(r) for r in out]

    def _resolved(self, row: dict) -> dict:
        """row with the path of a file the index keeps itself (an addition's uploaded bytes, stored
        relative to the index folder) made absolute for this folder, wherever it was moved."""
        path = row.get("path") or ""
        if not path:
            return row
        if not path.startswith("/"):
            return {**row, "path": str(self._root / path)}
        owned = self._owned(path)
        return row if owned is None else {**row, "path": str(self._root / owned)}

    def _stored(self, row: dict) -> dict:
        """row as written to a version: an index-owned file's path relative to the index folder."""
        owned = self._owned(row.get("path") or "")
        return row if owned is None else {**row, "path": owned}

    def _owned(self, path: str) -> str | None:
        """live/images/NAME when path (absolute, as written before paths were relative) is an addition's
        stored bytes of this index, here or under the folder it was moved from; None otherwise."""
        if not path.startswith("/") or "/live/images/" not in path:  # a dataset's photo: the common case
            return None
        parts = Path(path).parts
        if parts[-3:-1] != ("live", "images"):
            return None
        rel = f"live/images/{parts[-1]}"
        here = self._root / rel
        return rel if Path(path) == here or (not Path(path).is_file() and here.is_file()) else None

    def get(self, image_id: int) -> dict | None:
        """The metadata row of a live image id, or None."""
        with self.lock.read():
            pos = self.pos_of(image_id)
            return None if pos is None or not self.alive[pos] else self.row(pos)

    def all_rows(self):
        """Every metadata row in position order, live additions last (the version's read in pages)."""
        return map(self._resolved, itertools.chain(self.images, self.live.rows))

    def live_rows(self):
        """The metadata rows of the images not removed, in position order."""
        return (r for r, alive in zip(self.all_rows(), self.alive.tolist()) if alive)

    def added_with_key(self, key: str) -> int | None:
        """The id of the live addition made with this idempotency key, if any (kept until compaction)."""
        return self.live.keys.get(key)

    def summary(self) -> dict:
        """What the service reports about the index (GET /v1/index, /metrics)."""
        return {
            "version": self.version,
            "images": len(self),
            "base_images": self.num_base,
            "added": self.num_added,
            "removed": len(self.live.removed),
            "kinds": self.kinds,
            "backend": self.backend.describe(),
            "configuration": self.conf,
            "created": self.manifest.get("created", ""),
            "bytes": sum(self.file_sizes().values()),
            # a model-backed index (`vpr index --sfm`): how many images it poses, from which model
            "scene": None
            if self.scene is None
            else {
                "posed_images": self.scene.registered,
                "model": self.manifest.get("scene", {}).get("model"),
            },
        }

    def file_sizes(self) -> dict[str, int]:
        return self.base.file_sizes()

    def problem(self) -> str | None:
        return self.search.problem()

    # --- features (positions only grow and a position's features never change) --------------------
    def vectors(self, kind: str, positions: np.ndarray | None = None) -> np.ndarray:
        """[N + L, d] global descriptors of a kind, the version's and the live additions' (in memory), or
        only those at positions (without copying the rest)."""
        base, live = self.view.vectors[kind], self.view.live_vectors[kind]
        if positions is None:
            return np.concatenate([np.asarray(base), live])
        n, rows = self.num_base, np.asarray(positions).tolist()
        if not rows:
            return np.zeros((0, base.shape[1]), np.float32)
        return np.stack([base[p] if p < n else live[p - n] for p in rows])

    def features(self, pos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(kpts [n, 4], words [n], desc [n, D] or None) of the image at pos."""
        if pos < self.num_base:
            return self.base.features(pos)
        f = self._live_features(int(self.live.rows[pos - self.num_base]["id"]))
        return f.kpts, f.words, f.desc

    def xfeat_features(self, pos: int) -> tuple[np.ndarray, np.ndarray]:
        """(XFeat kpts [n, 2], desc [n, 64] int8) of the image at pos (none for an addition made without)."""
        if pos < self.num_base:
            return self.base.xfeat_features(pos)
        xfeat = self._live_features(int(self.live.rows[pos - self.num_base]["id"])).xfeat
        return xfeat if xfeat is not None else NO_XFEAT

    def _live_features(self, image_id: int) -> ImageFeatures:
        """An addition's features from its file in the live log; the latest LIVE_CACHE read kept (a query
        verifies a shortlist of ~10-100 images, and the next query often the same ones)."""
        with self._cache_lock:
            f = self._cache.get(image_id)
            if f is not None:
                self._cache.move_to_end(image_id)
                return f
        f = self.log.load_features(image_id)
        with self._cache_lock:
            self._cache[image_id] = f
            while len(self._cache) > LIVE_CACHE:
                self._cache.popitem(last=False)
        return f

    def num_keypoints(self, image_id: int) -> int:
        pos = self.pos_of(image_id)
        return 0 if pos is None else len(self.features(pos)[0])

    def records(self, positions: np.ndarray) -> list[ImageFeatures]:
        """Everything the index keeps of the images at positions (what compaction writes again); each
        kind's vectors gathered once for all of them."""
        vectors = {kind: self.vectors(kind, positions) for kind in self.kinds}
        out = []
        for i, pos in enumerate(np.asarray(positions).tolist()):
            kpts, words, desc = self.features(pos)
            xfeat = self.xfeat_features(pos) if self.xfeat is not None else None
            descriptors = {kind: vectors[kind][i] for kind in self.encoders}
            posed = self.scene.get(pos) if self.scene is not None else None
            out.append(ImageFeatures(kpts, desc, descriptors, xfeat, words, vectors["vlad"][i], posed))
        return out

    # --- search (scores, positions best first) ----------------------------------------------------
    def global_search(self, kind: str, v: np.ndarray, k: int, stage: str = "ann", prior: Prior | None = None):
        """(scores, pos) of the k nearest global descriptors of a kind (vpr.index.searcher)."""
        with self.lock.read():
            return self.search.global_search(kind, v, k, stage, prior)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None = None, max_postings: int = 0):
        """(scores, pos) of the k images of highest BoVW cosine similarity (> 0)."""
        with self.lock.read():
            return self.search.bovw_search(words, k, prior, max_postings)

    # --- changes (durable before they return; vpr.index.writer) ------------------------------------
    def add(
        self, row: dict, features: ImageFeatures, image_bytes: bytes | None = None, ext: str = "jpg"
    ) -> int:
        """Add an image durably (features and bytes first, then the log line); returns its id. features:
        encoded with this index (words, VLAD) and carrying every global descriptor kind it holds."""
        with self.lock.write():
            if self.replaced_by is not None:  # a caller that resolved this index before a compaction's swap
                return self.replaced_by.add(row, features, image_bytes, ext)
            op = self.writer.add(row, features, self.kinds, image_bytes, ext)
            self._commit(op, features)
            return op["id"]

    def add_prepared(self, new, image_bytes: bytes | None = None) -> int:
        """Add an image prepared by `vpr.index.additions.prepare` (its bytes kept when given); its id."""
        return self.add(new.row, new.features, image_bytes, new.ext)

    def remove(self, image_id: int) -> bool:
        """Remove an image durably; False when there is no such (live) image."""
        with self.lock.write():
            if self.replaced_by is not None:
                return self.replaced_by.remove(image_id)
            op = self.writer.remove(int(image_id))
            if op is None:
                return False
            self._commit(op)
            return True

    def catch_up(self) -> int:
        """Apply the log lines written after this index was loaded, by the index it is about to replace
        (a compaction's new version: changes made between its load and the swap); how many. Under the
        write lock, so that nothing is written meanwhile."""
        ops = [op for op in self.log.replay() if int(op["seq"]) > self.live.seq]
        for op in ops:
            self._commit(op)
        return len(ops)

    def _commit(self, op: dict, features: ImageFeatures | None = None) -> None:
        """A logged operation into every part and the search backend (under the write lock)."""
        self._apply(op, features)
        if op["op"] == "add":
            self.backend.add(self.pos_of(op["id"]))
        else:
            self.backend.remove(int(op["id"]))
