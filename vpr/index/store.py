"""Versioned on-disk index: one immutable directory per version, published atomically, checksummed.

Layout: INDEX/CURRENT names the live version; INDEX/vNNNN/ holds manifest.json (configuration,
package versions, counts, creation time, sha256 and size of every file), images.sqlite and arrays.
A version is written into INDEX/.tmp-*/ and renamed into place, then CURRENT is replaced atomically,
so a reader sees either the old or the new version, never a half-written one.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sqlite3
import tempfile
import threading
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from ..datasets.exif import is_index_folder as is_index  # noqa: F401 - one definition, layer 0
from ..errors import StorageError, VprIndexError, is_int
from ..ragged import Ragged

FORMAT = "vpr-index"
FORMAT_VERSION = 1
PACKAGES = ("vpr", "numpy", "faiss-cpu", "opencv-python-headless", "onnxruntime")
IMAGE_COLUMNS = (
    "id",
    "path",
    "name",
    "lat",
    "lon",
    "easting",
    "northing",
    "zone",
    "heading",
    "timestamp",
    "place",
)


def sha256(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def save_array(path: Path, arr: np.ndarray) -> None:
    """One array of a version being written (StorageError naming the file when the disk is full)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, np.ascontiguousarray(arr), allow_pickle=False)
    except OSError as exc:
        raise StorageError.of(path, exc) from None


def write_images_db(path: Path, rows) -> None:
    """SQLite table `images` with one row (a dict; any iterable of them) per database image."""
    con = sqlite3.connect(path)
    with con:
        con.execute(
            "CREATE TABLE images (id INTEGER PRIMARY KEY, path TEXT NOT NULL, name TEXT NOT NULL, "
            "lat REAL, lon REAL, easting REAL, northing REAL, zone TEXT, heading REAL, timestamp TEXT, "
            "place TEXT)"
        )
        con.executemany(
            f"INSERT INTO images VALUES ({','.join('?' * len(IMAGE_COLUMNS))})",
            (tuple(r.get(c) for c in IMAGE_COLUMNS) for r in rows),
        )
    con.close()


class ImageTable:
    """A version's image metadata, read from its SQLite table on demand: only the ids and lat/lon stay
    in memory (24 bytes per image, not a ~1 KB Python dict), a row is a primary-key lookup. Position
    p is the p-th image in id order, as in every other array of the version."""

    def __init__(self, path: Path, chunk: int = 100_000):
        self.path = path
        try:
            self._con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
            cur = self._con.execute("SELECT id, lat, lon FROM images ORDER BY id")
            ids, latlon = [], []
            while batch := cur.fetchmany(chunk):
                ids.append(np.array([r[0] for r in batch], np.int64))
                latlon.append(np.array([r[1:] for r in batch], float).reshape(-1, 2))  # None -> NaN
        except sqlite3.DatabaseError as exc:
            raise VprIndexError(f"{path}: unreadable image table ({exc})") from None
        self.ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        self.latlon = np.concatenate(latlon) if latlon else np.zeros((0, 2))
        self._lock = threading.Lock()  # one connection shared by the service's worker threads
        self._select = f"SELECT {','.join(IMAGE_COLUMNS)} FROM images"

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, pos: int) -> dict:
        return self.rows([pos])[0]

    def rows(self, positions) -> list[dict]:
        """The rows at many positions, in that order (one query per 500, under SQLite's variable limit)."""
        ids = [int(self.ids[p]) for p in positions]
        by_id = {}
        for i in range(0, len(ids), 500):
            part = ids[i : i + 500]
            with self._lock:
                found = self._con.execute(
                    f"{self._select} WHERE id IN ({','.join('?' * len(part))})", part
                ).fetchall()
            by_id |= {r[0]: dict(zip(IMAGE_COLUMNS, r)) for r in found}
        return [by_id[i] for i in ids]

    def __iter__(self):
        """Every row in position order (read in pages, not held)."""
        last = None
        while True:
            with self._lock:
                where = "" if last is None else "WHERE id > ? "
                page = self._con.execute(
                    f"{self._select} {where}ORDER BY id LIMIT 10000", () if last is None else (last,)
                ).fetchall()
            if not page:
                return
            yield from (dict(zip(IMAGE_COLUMNS, r)) for r in page)
            last = page[-1][0]

    def pos_of_ids(self, ids) -> np.ndarray:
        """Positions of image ids (the ids are sorted: a binary search), -1 for an id not in the table."""
        ids = np.asarray(ids, np.int64)
        if not len(self.ids):
            return np.full(len(ids), -1, np.int64)
        p = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
        return np.where(self.ids[p] == ids, p, -1)

    def pos_of(self, image_id: int) -> int | None:
        p = int(self.pos_of_ids([image_id])[0])
        return None if p < 0 else p

    def close(self) -> None:
        self._con.close()


def row_latlon(rows: list[dict]) -> np.ndarray:
    """[N, 2] lat/lon of metadata rows, NaN where unknown."""
    pos = [[np.nan if r[c] is None else r[c] for c in ("lat", "lon")] for r in rows]
    return np.array(pos, float).reshape(-1, 2)


MAX_ID = 2**63 - 1  # image ids and sequence numbers are SQLite integers (int64)


def _next_version(index_dir: Path) -> str:
    nums = [int(p.name[1:]) for p in index_dir.glob("v[0-9][0-9][0-9][0-9]") if p.is_dir()]
    return f"v{max(nums, default=0) + 1:04d}"


def fsync_path(path: Path) -> None:
    """fsync a file or a folder (a folder's entries: the names of the files created or renamed in it)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file below root, then every folder from the deepest up, so that the whole tree is on
    disk (contents and names) before anything refers to it."""
    folders = [root]
    for p in sorted(root.rglob("*")):
        if p.is_dir():
            folders.append(p)
        elif p.is_file():
            fsync_path(p)
    for d in sorted(folders, key=lambda d: len(d.parts), reverse=True):
        fsync_path(d)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def publish(index_dir: Path, staging: Path, manifest: dict) -> Path:
    """Checksum staging's files, write its manifest, move it to the next version and point CURRENT at it.
    Durable against power loss, not only a killed process: every file and folder of the version is
    fsync'd before the rename, the index folder after it, and CURRENT (written to a temporary file,
    fsync'd, renamed) before this returns, so a caller may drop what the version replaces (the folded
    log) once it has. The version folder gets the umask's permissions (mkdtemp makes it owner-only)."""
    files = {}
    for p in sorted(staging.rglob("*")):
        if p.is_file() and p.name != "manifest.json":
            files[p.relative_to(staging).as_posix()] = {"sha256": sha256(p), "bytes": p.stat().st_size}
    version = _next_version(index_dir)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "version": version,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "packages": package_versions(),
        **manifest,
        "files": files,
    }
    (staging / "manifest.json").write_text(json.dumps(manifest, indent=2))
    os.chmod(staging, 0o777 & ~_umask())
    fsync_tree(staging)
    target = index_dir / version
    os.replace(staging, target)
    try:
        fsync_path(index_dir)
        point_current(index_dir, version)
    except OSError:  # unless CURRENT names it already (only an fsync failed), this version is nobody's
        if _current_name(index_dir) != version:
            shutil.rmtree(target, ignore_errors=True)
        raise
    return target


def _current_name(index_dir: Path) -> str | None:
    try:
        return (index_dir / "CURRENT").read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None


def point_current(index_dir: Path, version: str) -> None:
    """Point CURRENT at a version folder's name, durably (a temporary file, fsync'd, renamed, the folder
    fsync'd): a crash leaves the old name or the new one, never a torn file."""
    tmp = index_dir / f".CURRENT.{os.getpid()}"
    try:
        tmp.write_text(version + "\n")
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, index_dir / "CURRENT")
        fsync_path(index_dir)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def unpublish(index_dir: Path, version_dir: Path, previous: str) -> None:
    """Undo a publish that its caller could not serve: CURRENT back to previous, the version folder
    gone (so a compaction that keeps failing never fills the disk with versions nobody serves)."""
    point_current(index_dir, previous)  # raises unless CURRENT names previous, durably
    shutil.rmtree(version_dir, ignore_errors=True)


def place_model(src: Path, dst: Path) -> None:
    """A version's model file: a hard link when src is a file of another version of the same index (a
    compaction's models are the ones it replaces: ~17 MB a version not written again), a copy otherwise
    (a model from outside the index, which its owner may change, or another file system). Versions are
    never written in place, and each one's checksums vouch for its files."""
    index_dir = next((d for d in Path(dst).resolve().parents if (d / "CURRENT").is_file()), None)
    src = Path(src)
    if index_dir is not None and src.resolve().is_relative_to(index_dir):
        try:
            os.link(src, dst)
            return
        except OSError:  # another file system, or links not allowed: a copy
            pass
    shutil.copyfile(src, dst)


def staging_dir(index_dir: Path) -> Path:
    index_dir.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=".tmp-", dir=index_dir))


def discard(staging: Path) -> None:
    shutil.rmtree(staging, ignore_errors=True)


def remove_stale_staging(index_dir: Path) -> list[str]:
    """Delete the staging folders (.tmp-*) and work folders of builds that were killed before they
    published; called by the holder of the writer lock, so no live build owns any of them."""
    gone = []
    for p in sorted(Path(index_dir).glob(".tmp-*")):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p.name)
    for p in sorted(Path(index_dir).glob(".CURRENT.*")):
        p.unlink(missing_ok=True)
    return gone


def current_version(index_dir: Path) -> Path:
    """The live version directory of an index (or the directory itself when it is a version)."""
    index_dir = Path(index_dir)
    if (index_dir / "manifest.json").is_file():
        return index_dir
    current = index_dir / "CURRENT"
    if not current.is_file():
        raise VprIndexError(f"{index_dir}: not a vpr index (no CURRENT file); build one with `vpr index`")
    try:
        name = current.read_bytes().decode("ascii").strip()
    except (OSError, UnicodeDecodeError):
        name = None
    if name is None or not re.fullmatch(r"v[0-9]{4,}", name):
        raise VprIndexError(
            f"{current}: does not name a version of this folder (v0001, v0002, ...); write the name of "
            f"the version to serve into it (the folders {index_dir}/v*)"
        )
    version = index_dir / name
    if not (version / "manifest.json").is_file():
        raise VprIndexError(f"{current}: names {version.name}, which has no manifest.json")
    return version


def version_with_inputs(index_dir: Path, inputs: str) -> Path | None:
    """The current version of index_dir when it was built from exactly these inputs (build.inputs_key)
    and has no live changes since, else None."""
    try:
        version = current_version(index_dir)
        manifest = json.loads((version / "manifest.json").read_text())
    except (VprIndexError, OSError, json.JSONDecodeError):
        return None
    log = Path(index_dir) / "live" / "wal.log"
    if manifest.get("inputs") != inputs or (log.is_file() and log.stat().st_size > 0):
        return None
    return version


def load_manifest(version_dir: Path, verify: bool = True) -> dict:
    """The manifest of a version, after checking format and (by default) every file's size and sha256."""
    path = version_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: not JSON, or not UTF-8
        raise VprIndexError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict):
        raise VprIndexError(f"{path}: unreadable manifest (not a JSON object)")
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise VprIndexError(
            f"{path}: index format {manifest.get('format')} v{manifest.get('format_version')} "
            f"is not {FORMAT} v{FORMAT_VERSION}; rebuild the index with this vpr"
        )
    _check_manifest(path, manifest)
    listed = manifest.get("files", {})
    for f in version_dir.rglob("*"):  # a file the manifest does not vouch for would load unchecked
        rel = f.relative_to(version_dir).as_posix()
        if f.is_file() and rel != "manifest.json" and rel not in listed:
            raise VprIndexError(
                f"{f}: not listed in the manifest; the index was altered, rebuild or restore it"
            )
    for rel, info in listed.items():
        f = version_dir / rel
        if not f.is_file():
            raise VprIndexError(f"{f}: file listed in the manifest is missing")
        if f.stat().st_size != info["bytes"] or (verify and sha256(f) != info["sha256"]):
            raise VprIndexError(
                f"{f}: checksum mismatch, the index is corrupt; rebuild it or restore the file"
            )
    return manifest


def _check_manifest(path: Path, manifest: dict) -> None:
    """The manifest's sections that loading reads, of the right types (one line naming what is wrong)."""
    problems = []
    conf = manifest.get("config")
    if not isinstance(conf, dict) or not isinstance(conf.get("bovw"), dict):
        problems.append("config and config.bovw must be objects")
    for key in ("folded_seq", "next_id"):
        v = manifest.get(key, 0)
        if not is_int(v, 0, MAX_ID):
            problems.append(f"{key} must be an integer from 0 to 2**63-1, got {json.dumps(v)[:40]}")
    for key in ("files", "counts"):
        if not isinstance(manifest.get(key, {}), dict):
            problems.append(f"{key} must be an object")
    files = manifest.get("files", {})
    if isinstance(files, dict):
        bad = [
            rel
            for rel, info in files.items()
            if not (
                isinstance(info, dict)
                and isinstance(info.get("bytes"), int)
                and isinstance(info.get("sha256"), str)
            )
        ]
        if bad:
            problems.append(f"files.{bad[0]} must hold bytes and sha256")
    if problems:
        raise VprIndexError(f"{path}: damaged manifest ({'; '.join(problems)}); rebuild or restore the index")


def load_array(path: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise VprIndexError(f"{path}: unreadable array ({exc})") from None


@dataclass
class LocalFeatures:
    """Database keypoints/words/descriptors, one ragged array each over the same offsets."""

    kpts: Ragged
    words: Ragged
    desc: Ragged | None

    @property
    def offsets(self) -> np.ndarray:
        return self.kpts.offsets

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        return self.kpts[i], self.words[i], None if self.desc is None else self.desc[i]


def local_features(folder: Path) -> LocalFeatures:
    offsets, desc = load_array(folder / "offsets.npy"), folder / "desc.npy"
    return LocalFeatures(
        Ragged(offsets, load_array(folder / "kpts.npy", True)),
        Ragged(offsets, load_array(folder / "words.npy", True)),
        Ragged(offsets, load_array(desc, True)) if desc.is_file() else None,
    )
