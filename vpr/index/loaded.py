"""A loaded index version plus its live additions/removals: what the query path reads.

Positions (`pos`) index the arrays: 0..N-1 are the version's images, N.. the live additions. Image ids
are the stable external names (equal to positions in a freshly built index, kept across compaction,
with gaps after it); `latlon` is where an image was taken. Everything that leaves the index (answers,
reports, the service) names images by id.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Self

import faiss
import numpy as np

from .. import ann, config, kinds, search
from ..backends import SearchBackend, get_backend
from ..bovw import InvertedFile
from ..errors import StorageError, VprIndexError
from ..grow import Grow
from ..kinds import stored
from ..log import logger
from ..search import Prior, SearchView
from . import scene, store
from .encode import CODEBOOK_NAMES, Codebooks, make_extractor
from .live import LiveLog, LiveSegment
from .record import ImageFeatures
from .scene import SceneArrays
from .xfeat import XFeatFeatures


class Index:
    """Everything a query needs, loaded from one verified version directory (+ its live log)."""

    def __init__(self, index_dir: Path, version_dir: Path, manifest: dict, live: bool = True):
        self.root, self.dir, self.manifest = index_dir, version_dir, manifest
        self.conf: dict = config.upgrade(manifest["config"])
        self.version: str = manifest["version"]
        self.images = store.ImageTable(version_dir / "images.sqlite")
        self.books = Codebooks.from_arrays(
            {n: store.load_array(version_dir / "vocab" / f"{n}.npy") for n in CODEBOOK_NAMES}
        )
        b = version_dir / "bovw"
        self.ivf = InvertedFile(
            *(store.load_array(b / f"{n}.npy", mmap=True) for n in ("ptr", "ids", "tf", "idf", "norms")),
            sqrt_tf=self.conf["bovw"]["sqrt_tf"],
        )
        vectors = {"vlad": store.load_array(version_dir / "vlad" / "vectors.npy", mmap=True)}
        self.encoders = {}  # each model kind's encoder (vpr.kinds), those the version has a folder of
        for kind in kinds.model_kinds():
            folder = version_dir / stored(kind)
            if folder.is_dir():
                from ..learned import LearnedEncoder

                vectors[kind] = store.load_array(folder / "vectors.npy", mmap=True)
                colour = (self.encoder_options(kind) or {}).get("colour")
                self.encoders[kind] = LearnedEncoder(folder / "model.onnx", colour=colour)
        self.local = store.local_features(version_dir / "local")
        self.xfeat = XFeatFeatures.load(version_dir / "xfeat")  # the tie-break's features (vpr.tiebreak)
        # poses and 3D points from a model (`vpr index --sfm`; vpr.pose), None without one
        self.scene = SceneArrays.load(version_dir / scene.FOLDER, self.local.offsets)
        self.extractor = make_extractor(self.conf["features"])
        self.num_base = len(self.images)
        sizes = {self.ivf.num_images, len(self.local.offsets) - 1, *(len(v) for v in vectors.values())}
        sizes |= {len(self.xfeat)} if self.xfeat is not None else set()
        sizes |= {len(self.scene)} if self.scene is not None else set()
        if sizes != {self.num_base}:
            raise VprIndexError(
                f"{version_dir}: component sizes disagree; the index is inconsistent, rebuild it"
            )
        self._exact: dict[str, faiss.Index] = {}  # built on first use by the `exact` evaluation stage
        self.view = SearchView(index_dir, version_dir, self.conf, vectors, self.ivf, self.pos_of_ids)
        # sequence numbers go on from the last folded one, so a change logged after compaction is replayed
        seq = int(manifest.get("folded_seq", 0))
        self.live = LiveSegment(kinds=tuple(vectors), vocab=len(self.ivf.idf), seq=seq)
        self.log = LiveLog(index_dir, manifest.get("folded_seq", 0))
        self._id_floor = 0  # ids below this were handed out by an earlier writer (the mark, stray files)
        # positions' metadata, grown per addition (amortised O(1)), never rebuilt at the size of the index
        self._latlon = Grow((2,), np.float64, self.images.latlon)
        self._alive = Grow((), bool, np.ones(self.num_base, bool))
        self._live_ids = Grow((), np.int64)
        self._live_pos: dict[int, int] = {}
        self._top_live_id = -1
        self._idf = np.asarray(self.ivf.idf)
        self.has_positions = bool(np.isfinite(self._latlon.view()[:, 0]).any())
        if live:
            for op in self.log.replay():
                self._apply(op)
            self._id_floor = self._check_strays()
        self._publish()
        section = manifest.get("backend", {"name": "faiss"})
        self.backend: SearchBackend = get_backend(section["name"])(self.view, section)
        if live:
            try:
                self.backend.sync()
            except BaseException:
                self.backend.close()
                raise

    @property
    def learned(self):
        """The learned kind's encoder (what the tie-break, sequences and loops use), None without one."""
        return self.encoders.get("learned")

    def encoder_options(self, kind: str) -> dict | None:
        """The options a model kind's descriptors were computed with ({"colour": ...}; None: the model's
        defaults, an index of an older version)."""
        path = self.dir / stored(kind) / "encoder.json"
        return json.loads(path.read_text()) if path.is_file() else None

    @classmethod
    def load(cls, path: str | Path, verify: bool = True, live: bool = True) -> Index:
        """Load the live version of an index directory (or a version directory) after checking its files."""
        version_dir = store.current_version(Path(path))
        manifest = store.load_manifest(version_dir, verify=verify)
        root = Path(path) if (Path(path) / "CURRENT").is_file() else version_dir.parent
        index = cls(root, version_dir, manifest, live)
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

    # --- metadata ---------------------------------------------------------------------------------
    def _grow(self, op: dict) -> None:
        """The positions' arrays after one applied operation: an addition appends its row, a removal
        clears its alive flag (a mask); O(1) whatever the size of the index."""
        if op["op"] == "add":
            row = op["row"]
            latlon = (
                np.nan if row.get("lat") is None else row["lat"],
                np.nan if row.get("lon") is None else row["lon"],
            )
            self._live_pos[int(op["id"])] = len(self._alive)
            self._latlon.append(latlon)
            self._alive.append(int(op["id"]) not in self.live.removed)
            self._live_ids.append(int(op["id"]))
            self._top_live_id = max(self._top_live_id, int(op["id"]))
            self.has_positions = self.has_positions or bool(np.isfinite(latlon[0]))
        elif op["op"] == "remove":
            pos = self.pos_of(int(op["id"]))
            if pos is not None:
                self._alive.view()[pos] = False

    def _publish(self) -> None:
        """The view a backend reads, pointed at the current buffers (views, no copies)."""
        v = self.view
        self.latlon = v.latlon = self._latlon.view()
        self.alive = v.alive = self._alive.view()
        v.live_vectors = {kind: self.live.matrix(kind, x.shape[1]) for kind, x in v.vectors.items()}
        v.live_bovw = self.live.bovw
        v.live_ids = self._live_ids.view()
        v.removed = self.live.removed

    def close(self) -> None:
        """Release the backend's connections (a Milvus Lite folder becomes free for another process)."""
        self.backend.close()
        self.images.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.alive.sum())

    @property
    def num_added(self) -> int:
        """Live additions since the version was built (removed ones included)."""
        return len(self.live.rows)

    @property
    def kinds(self) -> list[str]:
        """The global descriptor kinds the index holds (vlad, then its model kinds: vpr.kinds)."""
        return self.view.kinds()

    def row(self, pos: int) -> dict:
        return self.images[pos] if pos < self.num_base else self.live.rows[pos - self.num_base]

    def rows(self, positions: list[int]) -> list[dict]:
        """The metadata rows of many positions (one SQLite query for the base version's)."""
        base = iter(self.images.rows([p for p in positions if p < self.num_base]))
        return [next(base) if p < self.num_base else self.live.rows[p - self.num_base] for p in positions]

    def pos_of(self, image_id: int) -> int | None:
        """The position of an image id (base version or live addition, removed or not), or None."""
        pos = self.images.pos_of(image_id)
        return self._live_pos.get(image_id) if pos is None else pos

    def pos_of_ids(self, ids: np.ndarray) -> np.ndarray:
        """Positions of many image ids, -1 for an id the index does not hold."""
        ids = np.asarray(ids, np.int64)
        out = self.images.pos_of_ids(ids)
        missing = out < 0
        out[missing] = [self._live_pos.get(int(i), -1) for i in ids[missing]]
        return out

    def ids_of(self, positions) -> np.ndarray:
        """Image ids of positions."""
        pos = np.asarray(positions, np.int64)
        base = pos < self.num_base
        out = np.empty(len(pos), np.int64)
        out[base] = self.images.ids[pos[base]]
        out[~base] = self.view.live_ids[pos[~base] - self.num_base]
        return out

    def is_added(self, image_id: int) -> bool:
        """Whether an image id is a live addition (not in the version)."""
        return image_id in self._live_pos

    def next_id(self) -> int:
        """A fresh id: never one handed out before, even if that image was removed and compacted away, or
        its log line lost (the log's mark), or its files written but never acknowledged."""
        top = max(int(self.images.ids[-1]) if len(self.images) else -1, self._top_live_id)
        return max(top + 1, int(self.manifest.get("next_id", 0)), self._id_floor)

    def _check_strays(self) -> int:
        """The id floor from the log's mark and the feature files no log line refers to, which are
        reported (an addition written but not acknowledged: a crash before its log line) and never
        overwritten."""
        mark = self.log.mark()
        logged = {int(r["id"]) for r in self.live.rows}
        # a file of an id below the version's next id is a compaction's leftover (one interrupted before
        # its prune ended: the addition was folded, or removed and folded away), not a stray
        folded = int(self.manifest.get("next_id", 0)) if self.manifest.get("compacted_from") else 0
        strays = [i for i in self.log.orphans(logged) if i >= folded]
        if strays:
            logger.warning(
                "%s: %d feature file(s) with no log line (e.g. feats/%d.npz): additions that were never "
                "acknowledged (a crash before their log line); left in place, their ids not reused",
                self.log.dir,
                len(strays),
                strays[0],
            )
        return max([mark["next_id"] if mark else 0, *(i + 1 for i in strays)])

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

    def map_points(self, limit: int) -> list[list]:
        """[[id, lat, lon], ...] of the live images with a position, evenly subsampled to limit."""
        pos = np.nonzero(self.alive & ~np.isnan(self.latlon[:, 0]))[0]
        if len(pos) > limit:
            pos = pos[np.linspace(0, len(pos) - 1, limit).astype(int)]
        ids = self.ids_of(pos)
        return [[int(i), float(self.latlon[p, 0]), float(self.latlon[p, 1])] for i, p in zip(ids, pos)]

    def all_rows(self):
        """Every metadata row in position order, live additions last (the version's read in pages)."""
        return itertools.chain(self.images, self.live.rows)

    def live_rows(self):
        """The metadata rows of the images not removed, in position order."""
        return (r for r, alive in zip(self.all_rows(), self.alive.tolist()) if alive)

    def file_sizes(self) -> dict[str, int]:
        """Bytes of every file of the version, by path relative to it."""
        return {rel: f["bytes"] for rel, f in self.manifest["files"].items()}

    def problem(self) -> str | None:
        """Why searches would fail right now (the backend's view), or None."""
        return self.backend.problem()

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

    # --- search (scores, positions best first) ----------------------------------------------------
    def global_search(self, kind: str, v: np.ndarray, k: int, stage: str = "ann", prior: Prior | None = None):
        """(scores, pos) of the k nearest global descriptors of a kind (vlad, netvlad): through the
        backend (stage `ann`) or by brute force over the stored vectors (stage `exact`, the reference)."""
        if stage == "ann":
            return self.backend.global_search(kind, v, k, prior)
        view = self.view
        if prior is not None:
            allowed = search.within(view.latlon, view.alive, prior)
            return search.scan(view.vectors[kind], view.live_vectors[kind], view.alive, v, k, allowed)
        if kind not in self._exact:
            self._exact[kind] = ann.build(np.asarray(view.vectors[kind]), "Flat")
        D, I = ann.search(self._exact[kind], v[None], k + len(self.live.removed))
        return search.merge_live(D[0], I[0], view.live_vectors[kind], view.alive, v, k)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None = None, max_postings: int = 0):
        """(scores, pos) of the k images of highest BoVW cosine similarity (> 0); the query's words of
        posting lists longer than max_postings (> 0) left out."""
        return self.backend.bovw_search(words, k, prior, max_postings)

    def features(self, pos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(kpts [n, 4], words [n], desc [n, D] uint8 or None) of the image at pos."""
        if pos < self.num_base:
            return self.local.get(pos)
        j = pos - self.num_base
        return self.live.kpts[j], self.live.words[j], self.live.desc[j]

    def xfeat_features(self, pos: int) -> tuple[np.ndarray, np.ndarray]:
        """(XFeat kpts [n, 2], desc [n, 64] int8) of the image at pos (none for an addition made without)."""
        return self.xfeat.get(pos) if pos < self.num_base else self.live.xfeat[pos - self.num_base]

    # --- live updates -----------------------------------------------------------------------------
    def _apply(self, op: dict, features: ImageFeatures | None = None) -> None:
        """One operation into the live segment and the positions' arrays; an addition's features are read
        from its file unless given (the writer that just saved them)."""
        if op["op"] == "add" and features is None:
            features = self.log.load_features(op["id"])
        self.live.apply(op, features, self._idf, self.ivf.sqrt_tf)
        self._grow(op)
        self._publish()

    def add(
        self, row: dict, features: ImageFeatures, image_bytes: bytes | None = None, ext: str = "jpg"
    ) -> int:
        """Add an image durably (features and bytes first, then the log line); returns its id. features:
        encoded with this index (words, VLAD) and carrying every global descriptor kind it holds."""
        missing = [k for k in self.kinds if features.vector(k) is None]
        if missing:  # refused before anything is written
            raise VprIndexError(f"this index holds {'/'.join(missing)} descriptors: an addition needs them")
        image_id = self.next_id()
        row = {**row, "id": image_id}
        written = []
        try:
            if image_bytes is not None:
                path = self.log.image_path(image_id, ext)
                written.append(path)
                self.log.save_image(path, image_bytes)
                row["path"] = str(path.resolve())
            written.append(self.log.features_path(image_id))
            self.log.save_features(image_id, features)
            op = {"seq": self.live.seq + 1, "op": "add", "id": image_id, "row": row}
            self.log.append(op)
        except StorageError:
            for p in written:  # never acknowledged: nothing of it stays behind
                p.unlink(missing_ok=True)
            raise
        self._apply(op)
        self.backend.add(self.pos_of(image_id))
        return image_id

    def add_prepared(self, new, image_bytes: bytes | None = None) -> int:
        """Add an image prepared by `vpr.index.additions.prepare` (its bytes kept when given); its id."""
        return self.add(new.row, new.features, image_bytes, new.ext)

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

    def added_with_key(self, key: str) -> int | None:
        """The id of the live addition made with this idempotency key, if any (kept until compaction)."""
        return self.live.keys.get(key)

    def num_keypoints(self, image_id: int) -> int:
        pos = self.pos_of(image_id)
        return 0 if pos is None else len(self.features(pos)[0])

    def remove(self, image_id: int) -> bool:
        """Remove an image durably; False when there is no such (live) image."""
        if self.pos_of(image_id) is None or image_id in self.live.removed:
            return False
        op = {"seq": self.live.seq + 1, "op": "remove", "id": int(image_id)}
        self.log.append(op)
        self._apply(op)
        self.backend.remove(int(image_id))
        return True

    def get(self, image_id: int) -> dict | None:
        """The metadata row of a live image id, or None."""
        pos = self.pos_of(image_id)
        return None if pos is None or not self.alive[pos] else self.row(pos)
