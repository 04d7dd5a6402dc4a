"""The Milvus backend (pymilvus): one collection per index version with the global descriptors as dense
vectors (FLAT or HNSW, inner product), the BoVW tf-idf vectors as SPARSE_FLOAT_VECTOR (inverted index,
inner product = cosine, as the inverted file scores them) and lat/lon as scalar fields, so a position
prior is a filtered search. Additions and removals are Milvus upserts and deletes.

The same code talks to Milvus Lite (a local folder URI, the default INDEX/milvus.db; one process at a
time) and to a Milvus server or cluster (http://host:19530); VPR_MILVUS_URI and VPR_MILVUS_TOKEN
override the URI recorded in the manifest and supply credentials.
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import re
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import ann, geo
from ..errors import BackendError, ConfigError, IndexError_, VprError
from ..log import logger
from .base import Prior, SearchBackend

MAX_TOPK = 16384  # Milvus's largest limit per search
EMPTY_WORD = 2**32 - 2  # Milvus rejects empty sparse vectors: an image without words gets this unused one
REMOTE = ("http://", "https://", "tcp://", "grpc://", "unix:")
FLAT_MAX = ann.AUTO_FLAT_MAX  # `auto`: exact FLAT below this many images, HNSW above (as faiss's auto)


def _pymilvus():
    try:
        import pymilvus
    except ImportError:
        raise ConfigError(
            "the milvus backend needs pymilvus and milvus-lite: pip install 'vpr[scale]'"
        ) from None
    # milvus-lite and pymilvus log tracebacks of their own before raising; we report errors ourselves
    for name in ("milvus_lite", "pymilvus"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    return pymilvus


def is_remote(uri: str) -> bool:
    return uri.startswith(REMOTE)


def resolve_uri(uri: str | None, index_dir: Path) -> str:
    """A server URI as given, a Milvus Lite path made absolute (relative ones to the working directory,
    the default INDEX/milvus.db to the index directory)."""
    if uri is None:
        return str((Path(index_dir) / "milvus.db").resolve())
    return uri if is_remote(uri) else str(Path(uri).resolve())


_lite_users: Counter = Counter()  # open clients per Milvus Lite folder in this process


def connect(uri: str):
    """A MilvusClient, or an error that says what to do. Close it with `disconnect`."""
    pymilvus = _pymilvus()
    token = os.environ.get("VPR_MILVUS_TOKEN", "")
    try:
        client = pymilvus.MilvusClient(uri=uri, token=token) if token else pymilvus.MilvusClient(uri=uri)
        if not is_remote(uri):
            _lite_users[uri] += 1
        return client
    except pymilvus.exceptions.MilvusException as exc:
        if is_remote(uri):
            raise IndexError_(f"cannot reach Milvus at {uri}: {exc.message}") from None
        if _locked(Path(uri)):
            raise IndexError_(
                f"the Milvus Lite database {uri} is in use by another process. Milvus Lite allows one "
                "process at a time: stop the other one (a running `vpr serve` on this index?) or use a "
                "Milvus server (--milvus-uri http://host:19530)"
            ) from None
        raise IndexError_(f"cannot open the Milvus Lite database {uri}: {exc.message}") from None


def _locked(folder: Path) -> bool:
    """Whether another process holds the lock of a Milvus Lite folder."""
    try:
        with (folder / "LOCK").open("a") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(f, fcntl.LOCK_UN)
    except BlockingIOError:
        return True
    except OSError:
        return False
    return False


def disconnect(client, uri: str) -> None:
    """Close a client; the last one on a Milvus Lite folder stops its embedded server, which frees the
    folder for another process."""
    client.close()
    if not is_remote(uri):
        _lite_users[uri] -= 1
        if _lite_users[uri] <= 0:
            from milvus_lite.server_manager import server_manager_instance

            server_manager_instance.release_server(uri)


def _reason(exc: Exception) -> str:
    return getattr(exc, "message", None) or str(exc).strip().splitlines()[-1]


def _collection_name(index_dir: Path) -> str:
    slug = re.sub(r"[^0-9a-zA-Z_]", "_", Path(index_dir).resolve().name)[:150] or "index"
    return f"vpr_{slug}_{uuid.uuid4().hex[:8]}"


def _sparse(words: np.ndarray, weights: np.ndarray) -> dict[int, float]:
    return dict(zip(words.tolist(), weights.tolist())) if len(words) else {EMPTY_WORD: 1.0}


def _value(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _bbox_filter(prior: Prior) -> str:
    """A lat/lon box around the prior circle (exact distances are checked after the search)."""
    lat, lon, radius_m = prior
    dlat = math.degrees(radius_m / geo.EARTH_RADIUS_M)
    lo_lat, hi_lat = lat - dlat, lat + dlat
    expr = f"lat >= {lo_lat!r} and lat <= {hi_lat!r}"
    if abs(lat) + dlat >= 89.0:  # the box contains a pole: every longitude
        return expr
    dlon = math.degrees(radius_m / (geo.EARTH_RADIUS_M * math.cos(math.radians(abs(lat) + dlat))))
    if dlon >= 180.0:
        return expr
    lo, hi = lon - dlon, lon + dlon
    if lo < -180.0:
        return f"{expr} and (lon >= {lo + 360.0!r} or lon <= {hi!r})"
    if hi > 180.0:
        return f"{expr} and (lon >= {lo!r} or lon <= {hi - 360.0!r})"
    return f"{expr} and lon >= {lo!r} and lon <= {hi!r}"


class MilvusBackend(SearchBackend):
    name = "milvus"

    def __init__(self, index, section: dict):
        super().__init__(index, section)
        uri = os.environ.get("VPR_MILVUS_URI") or section["uri"]
        if not is_remote(uri) and not Path(uri).is_absolute():
            uri = str((index.root / uri).resolve())  # a Lite database inside the index directory
        self.uri, self.collection = uri, section["collection"]
        self._pending = False  # a logged change that has not reached Milvus yet
        self.conf = {**section.get("params", {})}
        self.client = connect(uri)
        try:
            self._check()
        except VprError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
            self.close()
            raise IndexError_(f"Milvus at {uri}: {_reason(exc)}") from None

    def _check(self) -> None:
        """The collection exists, is loaded and holds this index's descriptor kinds and dimensions."""
        index, uri = self.index, self.uri
        if not self.client.has_collection(self.collection):
            raise IndexError_(
                f"Milvus at {uri} has no collection {self.collection!r} for index {index.dir}: it was "
                "dropped, or VPR_MILVUS_URI points at another Milvus; rebuild with "
                "`vpr index ... --backend milvus`"
            )
        self._call("load", self.client.load_collection)
        fields = {f["name"]: f for f in self.client.describe_collection(self.collection)["fields"]}
        for kind, g in index.globals.items():
            dim = fields.get(kind, {}).get("params", {}).get("dim")
            if dim is None or int(dim) != g.vectors.shape[1]:
                raise IndexError_(
                    f"Milvus collection {self.collection!r} has no {g.vectors.shape[1]}-d {kind!r} field "
                    f"(found {dim}); it does not belong to {index.dir}"
                )

    # --- build -------------------------------------------------------------------------------------
    @classmethod
    def preflight(cls, conf, index_dir) -> None:
        mconf = conf["milvus"]  # values checked by config.validate
        uri = resolve_uri(mconf["uri"], index_dir)
        if not is_remote(uri):
            Path(uri).parent.mkdir(parents=True, exist_ok=True)
        client = connect(uri)
        try:
            if mconf["collection"] and client.has_collection(mconf["collection"]):
                raise IndexError_(
                    f"Milvus at {uri} already has a collection {mconf['collection']!r}; choose another "
                    "milvus.collection (or leave it unset for a fresh name)"
                )
        finally:
            disconnect(client, uri)

    @classmethod
    def create(cls, conf, index_dir, staging, ids, positions, vectors, bovw) -> dict:
        pymilvus = _pymilvus()
        mconf = conf["milvus"]
        uri = resolve_uri(mconf["uri"], index_dir)
        name = mconf["collection"] or _collection_name(index_dir)
        n = len(ids)
        kind_index = mconf["index"] if mconf["index"] != "auto" else ("FLAT" if n < FLAT_MAX else "HNSW")
        client = connect(uri)
        created = False
        try:
            if client.has_collection(name):
                raise IndexError_(
                    f"Milvus at {uri} already has a collection {name!r}; choose another milvus.collection"
                )
            dt = pymilvus.DataType
            schema = pymilvus.MilvusClient.create_schema(auto_id=False, enable_dynamic_field=False)
            schema.add_field("id", dt.INT64, is_primary=True)
            for kind, x in vectors.items():
                schema.add_field(kind, dt.FLOAT_VECTOR, dim=int(x.shape[1]))
            schema.add_field("bovw", dt.SPARSE_FLOAT_VECTOR)
            schema.add_field("lat", dt.DOUBLE, nullable=True)
            schema.add_field("lon", dt.DOUBLE, nullable=True)
            params = client.prepare_index_params()
            for kind in vectors:
                extra = (
                    {"M": mconf["hnsw_m"], "efConstruction": mconf["ef_construction"]}
                    if kind_index == "HNSW"
                    else {}
                )
                params.add_index(kind, index_type=kind_index, metric_type="IP", params=extra)
            params.add_index("bovw", index_type="SPARSE_INVERTED_INDEX", metric_type="IP")
            client.create_collection(name, schema=schema, index_params=params, consistency_level="Session")
            created = True
            logger.info("created Milvus collection %r at %s (%s, %d images)", name, uri, kind_index, n)
            batch, rows = int(mconf["batch"]), []
            with tqdm(total=n, desc="milvus insert", unit="img") as bar:
                for i, (words, weights) in enumerate(bovw):
                    rows.append(
                        cls._row(
                            int(ids[i]), positions[i], {k: x[i] for k, x in vectors.items()}, words, weights
                        )
                    )
                    if len(rows) == batch or i == n - 1:
                        client.insert(name, rows)
                        bar.update(len(rows))
                        rows = []
            client.flush(name)
        except BaseException as exc:
            if created:  # no version will refer to a half-filled collection
                try:
                    client.drop_collection(name)
                except Exception:  # noqa: BLE001 - best effort; the original error is what matters
                    logger.warning("could not drop the unfinished Milvus collection %r at %s", name, uri)
            if isinstance(exc, pymilvus.exceptions.MilvusException):
                raise IndexError_(f"Milvus at {uri}: {exc.message}") from None
            raise
        finally:
            disconnect(client, uri)
        inside = not is_remote(uri) and Path(uri).is_relative_to(Path(index_dir).resolve())
        return {
            "name": cls.name,
            # a Lite database inside the index directory is recorded relative to it (the index can move)
            "uri": str(Path(uri).relative_to(Path(index_dir).resolve())) if inside else uri,
            "collection": name,
            "params": {"index": kind_index, "ef": int(mconf["ef"])},
        }

    @staticmethod
    def _row(image_id: int, latlon, vecs: dict, words, weights) -> dict:
        return {
            "id": image_id,
            **{k: np.asarray(v, np.float32).tolist() for k, v in vecs.items()},
            "bovw": _sparse(np.asarray(words), np.asarray(weights)),
            "lat": _value(latlon[0]),
            "lon": _value(latlon[1]),
        }

    def fold(self, staging, ids, positions, vectors, bovw) -> dict:
        # the collection already holds every live addition and none of the removals
        return self.section

    # --- search ------------------------------------------------------------------------------------
    def _search(self, field: str, data, k: int, prior: Prior | None, params: dict):
        idx = self.index
        if self._pending:
            try:
                self._catch_up()
            except BackendError:
                pass  # the search below reports the outage
        limit = min(MAX_TOPK, k if prior is None else 2 * k + 16)
        inside = None if prior is None else idx.within(prior)
        while True:
            try:
                hits = self.client.search(
                    self.collection,
                    data=[data],
                    anns_field=field,
                    limit=limit,
                    filter=_bbox_filter(prior) if prior is not None else "",
                    search_params={"metric_type": "IP", "params": params},
                    output_fields=["id"],
                )[0]
            except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
                raise BackendError(
                    f"Milvus search on {self.collection!r} at {self.uri} failed: {_reason(exc)}"
                ) from None
            ids = np.array([h["id"] for h in hits], np.int64)
            scores = np.array([h["distance"] for h in hits], np.float32)
            pos = idx.positions_of(ids)
            ok = pos >= 0
            ok[ok] = idx.alive[pos[ok]]
            if inside is not None:  # the box is wider than the circle
                ok[ok] = np.isin(pos[ok], inside)
            if prior is None or ok.sum() >= k or len(hits) < limit or limit == MAX_TOPK:
                return ann.top_k(scores[ok], pos[ok], k)
            limit = min(MAX_TOPK, limit * 4)

    def global_search(self, kind: str, v: np.ndarray, k: int, prior: Prior | None):
        ef = max(int(self.conf.get("ef", 256)), 2 * k + 16)
        params = {"ef": ef} if self.conf.get("index") == "HNSW" else {}
        return self._search(kind, np.asarray(v, np.float32).tolist(), k, prior, params)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None):
        qw, qv = self.index.ivf.query_vector(words)
        if len(qw) == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        s, pos = self._search("bovw", _sparse(qw, qv), k, prior, {})
        return s[s > 0], pos[s > 0]

    # --- live updates ------------------------------------------------------------------------------
    def _live_row(self, pos: int) -> dict:
        idx = self.index
        j = pos - idx.num_base
        row = idx.row(pos)
        vecs = {kind: idx.live_vectors(kind)[j] for kind in idx.globals}
        return self._row(int(row["id"]), (row["lat"], row["lon"]), vecs, *idx.live.bovw[j])

    def _call(self, what: str, fn, *args, **kw):
        try:
            return fn(self.collection, *args, **kw)
        except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
            raise BackendError(
                f"Milvus {what} on {self.collection!r} at {self.uri} failed: {_reason(exc)}"
            ) from None

    def _write(self, what: str, fn, *args, **kw) -> None:
        """An upsert/delete after the log made the change durable, so the change stands even when Milvus
        fails: it is then logged as pending and the whole live segment is synced again at the next
        write or search (both idempotent), or at the next start."""
        try:
            self._catch_up()
            self._call(what, fn, *args, **kw)
        except BackendError as exc:
            self._pending = True
            logger.warning("%s; the change is in the index's log and will be sent again", exc)

    def _catch_up(self) -> None:
        if self._pending:
            self.sync()
            self._pending = False
            logger.info("Milvus collection %r caught up with the index's log", self.collection)

    def add(self, pos: int) -> None:
        self._write("upsert", self.client.upsert, [self._live_row(pos)])

    def remove(self, image_id: int) -> None:
        self._write("delete", self.client.delete, ids=[int(image_id)])

    def sync(self) -> None:
        """Upsert every live addition and delete every removal again: both are idempotent, so an
        operation logged just before a crash reaches Milvus."""
        idx = self.index
        live = [p for p in range(idx.num_base, idx.num_base + len(idx.live.rows)) if idx.alive[p]]
        for i in range(0, len(live), 256):
            self._call("upsert", self.client.upsert, [self._live_row(p) for p in live[i : i + 256]])
        if idx.live.removed:
            self._call("delete", self.client.delete, ids=sorted(idx.live.removed))
        if live or idx.live.removed:
            logger.info(
                "replayed %d additions and %d removals into Milvus collection %r",
                len(live),
                len(idx.live.removed),
                self.collection,
            )

    def problem(self) -> str | None:
        try:
            state = self.client.get_load_state(self.collection, timeout=3)
        except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
            return f"Milvus at {self.uri}: {_reason(exc)}"
        loaded = str(state.get("state", "")).endswith("Loaded")
        return None if loaded else f"Milvus collection {self.collection!r} is not loaded ({state})"

    def count(self) -> int:
        """Rows in the collection (removed ones excluded)."""
        res = self._call("count", self.client.query, filter="", output_fields=["count(*)"])
        return int(res[0]["count(*)"])

    def close(self) -> None:
        if self.client is not None:
            disconnect(self.client, self.uri)
            self.client = None

    def describe(self) -> str:
        return f"milvus {self.uri} collection {self.collection} ({self.conf.get('index')})"
