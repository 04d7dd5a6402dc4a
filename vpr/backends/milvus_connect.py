"""Connections to Milvus: a server or cluster (http://host:19530, credentials in VPR_MILVUS_TOKEN) or a
Milvus Lite folder, whose embedded server is shared by the clients of one process and stopped with the
last of them (so another process may open the folder)."""

from __future__ import annotations

import fcntl
import logging
import os
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError, VprIndexError

REMOTE = ("http://", "https://", "tcp://", "grpc://", "unix:")


def pymilvus_module():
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
    pymilvus = pymilvus_module()
    token = os.environ.get("VPR_MILVUS_TOKEN", "")
    try:
        client = pymilvus.MilvusClient(uri=uri, token=token) if token else pymilvus.MilvusClient(uri=uri)
        if not is_remote(uri):
            _lite_users[uri] += 1
        return client
    except pymilvus.exceptions.MilvusException as exc:
        if is_remote(uri):
            raise VprIndexError(f"cannot reach Milvus at {uri}: {exc.message}") from None
        if _locked(Path(uri)):
            raise VprIndexError(
                f"the Milvus Lite database {uri} is in use by another process. Milvus Lite allows one "
                "process at a time: stop the other one (a running `vpr serve` on this index?) or use a "
                "Milvus server (--milvus-uri http://host:19530)"
            ) from None
        raise VprIndexError(f"cannot open the Milvus Lite database {uri}: {exc.message}") from None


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


@dataclass(frozen=True)
class Capabilities:
    """What a Milvus can hold: sparse vectors (BoVW) and several vector fields in one collection from
    2.4, nullable scalar fields from 2.5; Milvus Lite (what pymilvus embeds) has all of them."""

    version: str
    sparse: bool
    nullable: bool
    multi_vector: bool


def capabilities(client) -> Capabilities:
    version = str(client.get_server_version())
    if version.startswith("milvus_lite"):
        return Capabilities(version, True, True, True)
    m = re.match(r"v?(\d+)\.(\d+)", version)
    major_minor = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
    return Capabilities(version, major_minor >= (2, 4), major_minor >= (2, 5), major_minor >= (2, 4))


def reason(exc: Exception) -> str:
    return getattr(exc, "message", None) or str(exc).strip().splitlines()[-1]
