"""A loaded index version plus its live additions/removals: the search primitives of the query path.

Positions (`pos`) index the arrays: 0..N-1 are the version's images, N.. the live additions. Image ids
are the stable external names (equal to positions in a freshly built index, kept across compaction).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import faiss
import numpy as np

from .. import ann, config, geo
from ..backends import Prior, SearchBackend, get_backend
from ..bovw import InvertedFile
from ..errors import IndexError_
from ..log import logger
from . import store
from .encode import Codebooks, make_extractor
from .live import LiveLog, LiveSegment, bovw_vector


def _load(path: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise IndexError_(f"{path}: unreadable array ({exc})") from None


@dataclass
class LocalFeatures:
    """Database keypoints/words/descriptors, concatenated; image i owns rows offsets[i]:offsets[i+1]."""

    offsets: np.ndarray
    kpts: np.ndarray
    words: np.ndarray
    desc: np.ndarray | None

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.kpts[a:b], self.words[a:b], None if self.desc is None else self.desc[a:b]


@dataclass
class GlobalDescriptors:
    """One kind of global descriptor (vlad, netvlad): stored vectors [N, d] (mmap) and the vectors of live
    additions; the search structure over them belongs to the backend."""

    vectors: np.ndarray
    live: list = field(default_factory=list)
    exact: faiss.Index | None = None

    @classmethod
    def load(cls, folder: Path) -> GlobalDescriptors:
        return cls(_load(folder / "vectors.npy", mmap=True))

    def live_matrix(self) -> np.ndarray:
        return np.stack(self.live) if self.live else np.zeros((0, self.vectors.shape[1]), np.float32)


class Index:
    """Everything a query needs, loaded from one verified version directory (+ its live log)."""

    def __init__(self, index_dir: Path, version_dir: Path, manifest: dict, live: bool = True):
        self.root, self.dir, self.manifest = index_dir, version_dir, manifest
        self.conf: dict = config.upgrade(manifest["config"])
        self.version: str = manifest["version"]
        self.images = store.ImageTable(version_dir / "images.sqlite")
        names = ("bovw_top", "bovw_leaves", "vlad_centroids", "pca_mean", "pca_proj")
        self.books = Codebooks.from_arrays({n: _load(version_dir / "vocab" / f"{n}.npy") for n in names})
        b = version_dir / "bovw"
        self.ivf = InvertedFile(
            *(_load(b / f"{n}.npy", mmap=True) for n in ("ptr", "ids", "tf", "idf", "norms")),
            sqrt_tf=self.conf["bovw"]["sqrt_tf"],
        )
        self.globals = {"vlad": GlobalDescriptors.load(version_dir / "vlad")}
        self.netvlad = None
        if (version_dir / "netvlad").is_dir():
            from ..netvlad import NetVLADEncoder

            self.globals["netvlad"] = GlobalDescriptors.load(version_dir / "netvlad")
            self.netvlad = NetVLADEncoder(version_dir / "netvlad" / "model.onnx", colour=self.netvlad_colour)
        loc = version_dir / "local"
        desc_path = loc / "desc.npy"
        self.local = LocalFeatures(
            _load(loc / "offsets.npy"),
            _load(loc / "kpts.npy", True),
            _load(loc / "words.npy", True),
            _load(desc_path, True) if desc_path.is_file() else None,
        )
        self.extractor = make_extractor(self.conf["features"])
        self.num_base = len(self.images)
        if not (
            self.num_base
            == self.ivf.num_images
            == len(self.globals["vlad"].vectors)
            == len(self.local.offsets) - 1
        ):
            raise IndexError_(
                f"{version_dir}: component sizes disagree; the index is inconsistent, rebuild it"
            )
        # sequence numbers go on from the last folded one, so a change logged after compaction is replayed
        self.live = LiveSegment(seq=int(manifest.get("folded_seq", 0)))
        self.log = LiveLog(index_dir, manifest.get("folded_seq", 0))
        if live:
            for op in self.log.replay():
                self._apply(op, refresh=False)
        self._refresh()
        section = manifest.get("backend", {"name": "faiss"})
        self.backend: SearchBackend = get_backend(section["name"])(self, section)
        if live:
            try:
                self.backend.sync()
            except BaseException:
                self.backend.close()
                raise

    @property
    def netvlad_colour(self) -> bool | None:
        """The colour mode the index's learned descriptor was computed with (None: the model's default)."""
        path = self.dir / "netvlad" / "encoder.json"
        return json.loads(path.read_text())["colour"] if path.is_file() else None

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
            len(index.live.rows),
            len(index.live.removed),
            index.books.bovw.size,
            index.globals["vlad"].vectors.shape[1],
            index.backend.describe(),
            version_dir,
        )
        return index

    # --- metadata ---------------------------------------------------------------------------------
    def _refresh(self) -> None:
        self.positions = np.concatenate([self.images.latlon, store.row_positions(self.live.rows)])
        self._live_pos = {r["id"]: self.num_base + j for j, r in enumerate(self.live.rows)}
        alive = np.ones(len(self.positions), bool)
        removed = [self.position(i) for i in self.live.removed]
        alive[[p for p in removed if p is not None]] = False
        self.alive = alive
        self._live = {kind: g.live_matrix() for kind, g in self.globals.items()}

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

    def row(self, pos: int) -> dict:
        return self.images[pos] if pos < self.num_base else self.live.rows[pos - self.num_base]

    def rows(self, positions: list[int]) -> list[dict]:
        """The metadata rows of many positions (one SQLite query for the base version's)."""
        base = iter(self.images.rows([p for p in positions if p < self.num_base]))
        return [next(base) if p < self.num_base else self.live.rows[p - self.num_base] for p in positions]

    def position(self, image_id: int) -> int | None:
        """The position of an image id (base version or live addition, removed or not), or None."""
        pos = self.images.position(image_id)
        return self._live_pos.get(image_id) if pos is None else pos

    def positions_of(self, ids: np.ndarray) -> np.ndarray:
        """Positions of many image ids, -1 for an id the index does not hold."""
        ids = np.asarray(ids, np.int64)
        out = self.images.positions_of(ids)
        missing = out < 0
        out[missing] = [self._live_pos.get(int(i), -1) for i in ids[missing]]
        return out

    def next_id(self) -> int:
        """A fresh id: never one handed out before, even if that image was removed and compacted away."""
        top = max(int(self.images.ids[-1]) if len(self.images) else -1, max(self._live_pos, default=-1))
        return max(top + 1, int(self.manifest.get("next_id", 0)))

    # --- search primitives (positions, best first) ----------------------------------------------
    def live_vectors(self, kind: str) -> np.ndarray:
        """[live additions, d] global descriptors of a kind."""
        return self._live[kind]

    def within(self, prior: Prior) -> np.ndarray:
        """Positions of the live images within a (lat, lon, radius_m) prior."""
        lat, lon, radius_m = prior
        d = geo.haversine_m(lat, lon, self.positions[:, 0], self.positions[:, 1])
        return np.nonzero((np.nan_to_num(d, nan=np.inf) <= radius_m) & self.alive)[0]

    def scan(self, kind: str, v: np.ndarray, k: int, allowed: np.ndarray):
        """Exact (scores, positions) of the k best among the allowed positions."""
        g, live = self.globals[kind], self._live[kind]
        base, extra = allowed[allowed < self.num_base], allowed[allowed >= self.num_base]
        s = np.concatenate([np.asarray(g.vectors[base]) @ v, live[extra - self.num_base] @ v])
        cand = np.concatenate([base, extra])
        ok = self.alive[cand]
        return ann.top_k(s[ok], cand[ok], k)

    def global_search(self, kind: str, v: np.ndarray, k: int, stage: str = "ann", prior: Prior | None = None):
        """(scores, positions) of the k nearest global descriptors of a kind (vlad, netvlad): through the
        backend (stage `ann`) or by brute force over the stored vectors (stage `exact`, the reference)."""
        if stage == "ann":
            return self.backend.global_search(kind, v, k, prior)
        if prior is not None:
            return self.scan(kind, v, k, self.within(prior))
        g = self.globals[kind]
        if g.exact is None:  # built once: the exact reference of the `exact` evaluation stage
            g.exact = ann.build(np.asarray(g.vectors), "Flat")
        D, I = ann.search(g.exact, v[None], k + len(self.live.removed))
        return self.merge_live(kind, v, D[0], I[0], k)

    def merge_live(self, kind: str, v: np.ndarray, scores, positions, k: int):
        """The k best of a base-version search (scores, positions; -1 = none) and an exact scan of the
        live additions, removed images left out."""
        live = self._live[kind]
        keep = positions >= 0
        s = np.concatenate([scores[keep], live @ v])
        cand = np.concatenate([positions[keep], np.arange(self.num_base, self.num_base + len(live))])
        ok = self.alive[cand]
        return ann.top_k(s[ok], cand[ok], k)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None = None):
        """(scores, positions) of the k images of highest BoVW cosine similarity (> 0)."""
        return self.backend.bovw_search(words, k, prior)

    def features(self, pos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(kpts [n, 4], words [n], desc [n, D] uint8 or None) of the image at pos."""
        if pos < self.num_base:
            return self.local.get(pos)
        j = pos - self.num_base
        return self.live.kpts[j], self.live.words[j], self.live.desc[j]

    # --- live updates -----------------------------------------------------------------------------
    def _apply(self, op: dict, refresh: bool = True) -> None:
        if op["op"] == "add":
            f = self.log.load_features(op["id"])
            self.live.rows.append(op["row"])
            if op["row"].get("idempotency_key") is not None:
                self.live.keys[op["row"]["idempotency_key"]] = int(op["id"])
            self.live.kpts.append(f["kpts"])
            self.live.desc.append(f["desc"])
            self.live.words.append(f["words"])
            self.globals["vlad"].live.append(f["vlad"].astype(np.float32))
            if "netvlad" in self.globals:
                if "netvlad" not in f:
                    raise IndexError_(f"added image {op['id']} has no NetVLAD descriptor; re-add it")
                self.globals["netvlad"].live.append(f["netvlad"].astype(np.float32))
            self.live.bovw.append(bovw_vector(f["words"], np.asarray(self.ivf.idf), self.ivf.sqrt_tf))
        elif op["op"] == "remove":
            self.live.removed.add(int(op["id"]))
        self.live.seq = max(self.live.seq, int(op["seq"]))
        if refresh:
            self._refresh()

    def add(
        self,
        row: dict,
        kpts,
        desc,
        words,
        vlad,
        image_bytes: bytes | None = None,
        ext: str = "jpg",
        netvlad: np.ndarray | None = None,
    ) -> int:
        """Add an image durably (features and bytes first, then the log line); returns its id."""
        if "netvlad" in self.globals and netvlad is None:  # refused before anything is written
            raise IndexError_("this index holds learned descriptors: an addition needs its netvlad vector")
        image_id = self.next_id()
        row = {**row, "id": image_id}
        if image_bytes is not None:
            path = self.log.image_path(image_id, ext)
            from .live import write_durable

            write_durable(path, image_bytes)
            row["path"] = str(path.resolve())
        self.log.save_features(image_id, kpts, desc, words, vlad, netvlad)
        op = {"seq": self.live.seq + 1, "op": "add", "id": image_id, "row": row}
        self.log.append(op)
        self._apply(op)
        self.backend.add(self.position(image_id))
        return image_id

    def added_with_key(self, key: str) -> int | None:
        """The id of the live addition made with this idempotency key, if any (kept until compaction)."""
        return self.live.keys.get(key)

    def num_keypoints(self, image_id: int) -> int:
        pos = self.position(image_id)
        return 0 if pos is None else len(self.features(pos)[0])

    def remove(self, image_id: int) -> bool:
        """Remove an image durably; False when there is no such (live) image."""
        if self.position(image_id) is None or image_id in self.live.removed:
            return False
        op = {"seq": self.live.seq + 1, "op": "remove", "id": int(image_id)}
        self.log.append(op)
        self._apply(op)
        self.backend.remove(int(image_id))
        return True

    def get(self, image_id: int) -> dict | None:
        """The metadata row of a live image id, or None."""
        pos = self.position(image_id)
        return None if pos is None or not self.alive[pos] else self.row(pos)
