"""The Milvus backend (pymilvus): one collection per index version with the global descriptors as dense
vectors (FLAT or HNSW, inner product), the BoVW tf-idf vectors as SPARSE_FLOAT_VECTOR (inverted index,
inner product = cosine, as the inverted file scores them) and lat/lon as scalar fields, so a position
prior is a filtered search. Additions and removals are Milvus upserts and deletes. What the server
can hold is read from it at build time (milvus_connect.capabilities) and recorded: a Milvus 2.3 has no
sparse vectors (BoVW then stays in the index's own inverted file) and one vector field per collection
(one collection per descriptor kind then).

The same code talks to Milvus Lite (a local folder URI, the default INDEX/milvus.db; one process at a
time) and to a Milvus server or cluster (http://host:19530); VPR_MILVUS_URI and VPR_MILVUS_TOKEN
override the URI recorded in the manifest and supply credentials.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import ann, search
from ..errors import BackendError, VprError, VprIndexError
from ..kinds import stored
from ..log import logger
from ..search import Prior
from .base import SearchBackend
from .milvus_connect import (
    capabilities,
    connect,
    disconnect,
    is_remote,
    pymilvus_module,
    reason,
    resolve_uri,
)
from .milvus_rows import bbox_filter, collection_name, create_collections, milvus_row, sparse

MAX_TOPK = 16384  # Milvus's largest limit per search
FLAT_MAX = ann.AUTO_FLAT_MAX  # `auto`: exact FLAT below this many images, HNSW above (as faiss's auto)


class MilvusBackend(SearchBackend):
    name = "milvus"

    def __init__(self, view, section: dict):
        super().__init__(view, section)
        uri = os.environ.get("VPR_MILVUS_URI") or section["uri"]
        if not is_remote(uri) and not Path(uri).is_absolute():
            uri = str((view.root / uri).resolve())  # a Lite database inside the index directory
        self.uri, self.collection = uri, section["collection"]
        # the collection of each descriptor kind: one for all (Milvus 2.4+), or one per kind on a Milvus
        # that allows one vector field per collection (2.3); older manifests: one for all
        # (keyed by the kinds' stored names, as the fields are: vpr.kinds.stored)
        self.layout = section.get("collections") or {stored(k): self.collection for k in view.vectors}
        self.names = sorted(set(self.layout.values()))
        self._pending = False  # a logged change that has not reached Milvus yet
        self.conf = {**section.get("params", {})}
        # what the collection holds (recorded at build from the server's capabilities; older manifests:
        # everything): BoVW as sparse vectors, or in the index's own inverted file; nullable lat/lon
        self.remote_bovw = section.get("bovw", "milvus") == "milvus"
        self.nullable = section.get("nullable", True)
        self.client = connect(uri)
        try:
            self._check()
        except VprError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
            self.close()
            raise VprIndexError(f"Milvus at {uri}: {reason(exc)}") from None

    def _check(self) -> None:
        """The collections exist, are loaded and hold this index's descriptor kinds and dimensions."""
        view, uri = self.view, self.uri
        for name in self.names:
            if not self.client.has_collection(name):
                raise VprIndexError(
                    f"Milvus at {uri} has no collection {name!r} for index {view.dir}: it was "
                    "dropped, or VPR_MILVUS_URI points at another Milvus; rebuild with "
                    "`vpr index ... --backend milvus`"
                )
            self._call("load", self.client.load_collection, name)
        for kind, x in view.vectors.items():
            name = self.layout.get(stored(kind), self.collection)
            fields = {f["name"]: f for f in self.client.describe_collection(name)["fields"]}
            dim = fields.get(stored(kind), {}).get("params", {}).get("dim")
            if dim is None or int(dim) != x.shape[1]:
                raise VprIndexError(
                    f"Milvus collection {name!r} has no {x.shape[1]}-d {stored(kind)!r} field "
                    f"(found {dim}); it does not belong to {view.dir}"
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
                raise VprIndexError(
                    f"Milvus at {uri} already has a collection {mconf['collection']!r}; choose another "
                    "milvus.collection (or leave it unset for a fresh name)"
                )
        finally:
            disconnect(client, uri)

    @classmethod
    def create(cls, conf, index_dir, staging, ids, latlon, vectors, bovw) -> dict:
        pymilvus = pymilvus_module()
        mconf = conf["milvus"]
        uri = resolve_uri(mconf["uri"], index_dir)
        name = mconf["collection"] or collection_name(index_dir)
        kind_index = (
            mconf["index"] if mconf["index"] != "auto" else ("FLAT" if len(ids) < FLAT_MAX else "HNSW")
        )
        client = connect(uri)
        created = []
        try:
            if client.has_collection(name):
                raise VprIndexError(
                    f"Milvus at {uri} already has a collection {name!r}; choose another milvus.collection"
                )
            caps = capabilities(client)
            if not caps.sparse:
                logger.warning(
                    "Milvus at %s is %s, which has no sparse vectors (Milvus 2.4 or later): the BoVW "
                    "search stays in the index's own inverted file; the global descriptors go to Milvus",
                    uri,
                    caps.version,
                )
            spec = {"name": name, "index": kind_index, "conf": mconf, "caps": caps}
            fields = {stored(k): x for k, x in vectors.items()}  # one field per kind, by its stored name
            layout = create_collections(client, pymilvus, spec, created, ids, latlon, fields, bovw)
        except BaseException as exc:
            for cname in created:  # no version will refer to a half-filled collection
                try:
                    client.drop_collection(cname)
                except Exception:  # noqa: BLE001 - best effort; the original error is what matters
                    logger.warning("could not drop the unfinished Milvus collection %r at %s", cname, uri)
            if isinstance(exc, pymilvus.exceptions.MilvusException):
                raise VprIndexError(f"Milvus at {uri}: {exc.message}") from None
            raise
        finally:
            disconnect(client, uri)
        inside = not is_remote(uri) and Path(uri).is_relative_to(Path(index_dir).resolve())
        return {
            "name": cls.name,
            # a Lite database inside the index directory is recorded relative to it (the index can move)
            "uri": str(Path(uri).relative_to(Path(index_dir).resolve())) if inside else uri,
            "collection": name,
            "collections": layout,
            "params": {"index": kind_index, "ef": int(mconf["ef"])},
            "bovw": "milvus" if caps.sparse else "local",
            "nullable": caps.nullable,
            "server_version": caps.version,
        }

    def fold(self, staging, ids, latlon, vectors, bovw) -> dict:
        # the collection already holds every live addition and none of the removals
        return self.section

    # --- search ------------------------------------------------------------------------------------
    def _search(self, field: str, data, k: int, prior: Prior | None, params: dict):
        view = self.view
        if self._pending:
            try:
                self._catch_up()
            except BackendError:
                pass  # the search below reports the outage
        limit = min(MAX_TOPK, k if prior is None else 2 * k + 16)
        inside = None if prior is None else search.within(view.latlon, view.alive, prior)
        while True:
            try:
                hits = self.client.search(
                    self.layout.get(field, self.collection),
                    data=[data],
                    anns_field=field,
                    limit=limit,
                    filter=bbox_filter(prior) if prior is not None else "",
                    search_params={"metric_type": "IP", "params": params},
                    output_fields=["id"],
                )[0]
            except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
                raise BackendError(
                    f"Milvus search on {self.collection!r} at {self.uri} failed: {reason(exc)}"
                ) from None
            ids = np.array([h["id"] for h in hits], np.int64)
            scores = np.array([h["distance"] for h in hits], np.float32)
            pos = view.pos_of(ids)
            ok = pos >= 0
            ok[ok] = view.alive[pos[ok]]
            if inside is not None:  # the box is wider than the circle
                ok[ok] = np.isin(pos[ok], inside)
            if prior is None or ok.sum() >= k or len(hits) < limit or limit == MAX_TOPK:
                return search.top_k(scores[ok], pos[ok], k)
            limit = min(MAX_TOPK, limit * 4)

    def global_search(self, kind: str, v: np.ndarray, k: int, prior: Prior | None):
        ef = max(int(self.conf.get("ef", 256)), 2 * k + 16)
        params = {"ef": ef} if self.conf.get("index") == "HNSW" else {}
        return self._search(stored(kind), np.asarray(v, np.float32).tolist(), k, prior, params)

    def bovw_search(self, words: np.ndarray, k: int, prior: Prior | None, max_postings: int = 0):
        if not self.remote_bovw:
            return search.bovw_search(self.view, words, k, prior, max_postings)
        qw, qv = self.view.ivf.query_vector(words, max_postings)
        if len(qw) == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        s, pos = self._search("bovw", sparse(qw, qv), k, prior, {})
        return s[s > 0], pos[s > 0]

    # --- live updates ------------------------------------------------------------------------------
    def _live_rows(self, positions: list[int]) -> dict[str, list[dict]]:
        """The rows of live additions for each collection (each holds its kinds' vectors only)."""
        view, out = self.view, {name: [] for name in self.names}
        flags = {"with_bovw": self.remote_bovw, "nullable": self.nullable}
        for pos in positions:
            j = pos - view.num_base
            words, weights = view.live_bovw[j]
            for name in self.names:
                vecs = {
                    stored(k): x[j] for k, x in view.live_vectors.items() if self.layout[stored(k)] == name
                }
                out[name].append(
                    milvus_row(int(view.live_ids[j]), view.latlon[pos], vecs, words, weights, **flags)
                )
        return out

    def _call(self, what: str, fn, collection: str, *args, **kw):
        try:
            return fn(collection, *args, **kw)
        except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
            raise BackendError(
                f"Milvus {what} on {collection!r} at {self.uri} failed: {reason(exc)}"
            ) from None

    def _upsert(self, positions: list[int]) -> None:
        for name, rows in self._live_rows(positions).items():
            self._call("upsert", self.client.upsert, name, rows)

    def _delete(self, ids: list[int]) -> None:
        for name in self.names:
            self._call("delete", self.client.delete, name, ids=ids)

    def _write(self, fn, *args) -> None:
        """An upsert/delete after the log made the change durable, so the change stands even when Milvus
        fails: it is then logged as pending and the whole live segment is synced again at the next
        write or search (both idempotent), or at the next start."""
        try:
            self._catch_up()
            fn(*args)
        except BackendError as exc:
            self._pending = True
            logger.warning("%s; the change is in the index's log and will be sent again", exc)

    def _catch_up(self) -> None:
        if self._pending:
            self.sync()
            self._pending = False
            logger.info("Milvus collection %r caught up with the index's log", self.collection)

    def add(self, pos: int) -> None:
        self._write(self._upsert, [pos])

    def remove(self, image_id: int) -> None:
        self._write(self._delete, [int(image_id)])

    def sync(self) -> None:
        """Upsert every live addition and delete every removal again: both are idempotent, so an
        operation logged just before a crash reaches Milvus."""
        live, removed = self.view.live_positions(), sorted(self.view.removed)
        for i in range(0, len(live), 256):
            self._upsert(live[i : i + 256])
        if removed:
            self._delete(removed)
        if live or removed:
            logger.info(
                "replayed %d additions and %d removals into Milvus collection %r",
                len(live),
                len(removed),
                self.collection,
            )

    def problem(self) -> str | None:
        for name in self.names:
            try:
                state = self.client.get_load_state(name, timeout=3)
            except Exception as exc:  # noqa: BLE001 - pymilvus raises MilvusException and gRPC errors
                return f"Milvus at {self.uri}: {reason(exc)}"
            if not str(state.get("state", "")).endswith("Loaded"):
                return f"Milvus collection {name!r} is not loaded ({state})"
        return None

    def close(self) -> None:
        if self.client is not None:
            disconnect(self.client, self.uri)
            self.client = None

    def describe(self) -> str:
        where = "" if self.remote_bovw else ", BoVW in the local inverted file"
        names = ", ".join(self.names)
        return f"milvus {self.uri} collection{'s' if len(self.names) > 1 else ''} {names} ({self.conf.get('index')}{where})"
