"""The write-ahead log of additions and removals on top of a published version, durable before they
are acknowledged (vpr.index.live replays it in memory).

INDEX/live/ holds a write-ahead log (wal.log, one JSON line per operation, fsync'd) and, per added
image, its features (feats/ID.npz) and uploaded bytes (images/ID.EXT), written and fsync'd before the
log line that refers to them. Each line carries a CRC-32 of its operation. Replaying the log on load
restores every acknowledged operation; a torn last line (a crash mid-write, never acknowledged) is
ignored, and the writer cuts it off before its next append so that no acknowledged line is ever glued
onto it. A corrupt line anywhere else refuses to load, naming the line. `vpr compact` folds the log
into a new version and records the last folded sequence number; sequence numbers (and image ids) go
on growing from there, so a crash between publishing and truncating the log cannot apply an operation
twice, and an operation logged after compaction is never mistaken for a folded one.

The log proves its own completeness: sequence numbers are contiguous (a gap refuses to load, naming it),
and after each append, before the acknowledgement, a mark outside the log (live/wal.mark) records the last
acknowledged sequence number and the next free image id. A log that is emptied, cut short or missing
while the mark says more was acknowledged refuses to load, naming how many changes are gone; ids are
never handed out twice; once a log has had its format line, the line and every record's CRC are required.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import StorageError, VprIndexError, is_int
from ..log import logger
from .record import ImageFeatures
from .store import MAX_ID, fsync_path


def write_durable(path: Path, data: bytes) -> None:
    """Write a file so that it survives a crash once this returns (tmp + fsync + rename + dir fsync).
    A failed write (a full disk) removes its temporary file and raises StorageError naming the file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tmp.open("wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_path(path.parent)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StorageError.of(path, exc) from None


RESTORE = "restore INDEX/live/wal.log from a backup (or rebuild with --discard-changes to drop them)"
ACCEPT_MISSING_MARK = "VPR_ACCEPT_MISSING_MARK"  # set (to 1) by `--accept-missing-mark`


def accepts_missing_mark() -> bool:
    """Whether the operator said to load a log whose completeness mark is gone (`--accept-missing-mark`)."""
    return os.environ.get(ACCEPT_MISSING_MARK, "").strip().lower() in ("1", "true", "yes")


class LiveLog:
    """The write-ahead log of one index directory."""

    def __init__(self, index_dir: Path, folded_seq: int = 0):
        self.dir = Path(index_dir) / "live"
        self.path = self.dir / "wal.log"
        self.mark_path = self.dir / "wal.mark"
        self.folded_seq = folded_seq
        self.failed: str | None = None  # why appends are refused (a failed append that could not be undone)

    def mark(self) -> dict | None:
        """The completeness mark ({seq, next_id, checked_from}), None for a log written before marks."""
        if not self.mark_path.is_file():
            if self.mark_path.exists() or self.mark_path.is_symlink():
                raise VprIndexError(
                    f"{self.mark_path}: the log's completeness mark is not a regular file; move it away and "
                    "restore the mark (it records the last acknowledged change)"
                )
            return None
        try:
            mark = json.loads(self.mark_path.read_bytes())
            if not all(is_int(mark.get(k), 0, MAX_ID) for k in ("seq", "next_id", "checked_from")):
                raise ValueError(f"needs integer seq, next_id and checked_from from 0 to {MAX_ID}")
            if mark["checked_from"] > mark["seq"] + 1:
                raise ValueError("checked_from beyond the last acknowledged sequence number")
        except (ValueError, UnicodeDecodeError, AttributeError) as exc:
            raise VprIndexError(
                f"{self.mark_path}: the log's completeness mark is damaged ({exc}); it records the last "
                "acknowledged change: restore it from a backup"
            ) from None
        return mark

    def _write_mark(self, op: dict, mark: dict | None, checked_from: int) -> None:
        """After op is durable in the log and before it is acknowledged: the mark moves on to it."""
        next_id = int(op["id"]) + 1 if op["op"] == "add" else 0
        body = {
            "seq": int(op["seq"]),
            "next_id": max(next_id, mark["next_id"] if mark else 0),
            "checked_from": mark["checked_from"] if mark else checked_from,
        }
        write_durable(self.mark_path, json.dumps(body, separators=(",", ":")).encode())

    def _check_file(self) -> bool:
        """Whether there is a log file; VprIndexError when something else stands in its place."""
        if self.path.is_file():
            return True
        if self.path.exists() or self.path.is_symlink():
            raise VprIndexError(
                f"{self.path}: the write-ahead log is not a regular file; move it away (it may hold "
                "acknowledged changes) and restore the log"
            )
        return False

    def replay(self) -> list[dict]:
        """The operations not yet folded into the version, in order; a torn last line is dropped. A line
        repeated with the same sequence number is applied once; a log that starts with the format header
        requires every line's checksum. Checked against the mark: contiguous sequence numbers from the
        folded one, up to at least the last acknowledged one (VprIndexError naming what is missing)."""
        mark = self.mark()
        lines = self.path.read_bytes().split(b"\n") if self._check_file() else [b""]
        torn = lines.pop()  # after the last newline: empty, or a line a crash cut short
        if torn.strip():
            logger.warning("%s: ignoring a torn last line (an unacknowledged write)", self.path)
        if mark is None:
            self._without_mark(lines)
        ops, seen = [], {}
        checked = bool(lines) and is_header(lines[0])
        strict_from = mark["checked_from"] if mark else None  # lines from this seq on need their CRC
        if strict_from == 0 and any(ln.strip() for ln in lines) and not checked:
            raise VprIndexError(f"{self.path}: the log's format line is missing (line 1); {RESTORE}")
        for n, line in enumerate(lines[1:] if checked else lines, start=2 if checked else 1):
            if not line.strip():
                continue
            where = f"{self.path}: line {n}"
            op = parse_record(line, where, require_crc=checked or strict_from == 0, crc_from=strict_from)
            if op["seq"] in seen:
                if seen[op["seq"]] != op:
                    raise VprIndexError(
                        f"{where} reuses sequence number {op['seq']} for another change; the log is "
                        "damaged: restore INDEX/live/wal.log from a backup"
                    )
                logger.warning("%s repeats sequence number %d: applied once", where, op["seq"])
                continue
            seen[op["seq"]] = op
            if op["seq"] > self.folded_seq:
                expected = ops[-1]["seq"] + 1 if ops else self.folded_seq + 1
                if op["seq"] != expected:
                    raise VprIndexError(
                        f"{where}: sequence number {op['seq']} where {expected} was expected: "
                        f"{abs(op['seq'] - expected)} change(s) missing from the log; {RESTORE}"
                    )
                ops.append(op)
        top = ops[-1]["seq"] if ops else self.folded_seq
        if mark is not None and mark["seq"] > top:
            raise VprIndexError(
                f"{self.path}: the log ends at sequence number {top} but {mark['seq']} was acknowledged "
                f"({mark['seq'] - top} acknowledged change(s) missing: the log was emptied, cut or "
                f"removed); {RESTORE}"
            )
        return ops

    def _without_mark(self, lines: list[bytes]) -> None:
        """A log read without its mark: nothing can tell a log cut short or emptied from a complete one,
        so an index that has had changes (lines, a folded sequence number, added images' files) loads
        only when the operator says so, with a warning of what cannot be checked."""
        feats = self.dir / "feats"
        had = sum(bool(ln.strip()) and not is_header(ln) for ln in lines)
        if not (had or self.folded_seq > 0 or (feats.is_dir() and any(feats.glob("*.npz")))):
            return  # an index that never had a change: there is nothing to lose
        if not accepts_missing_mark():
            raise VprIndexError(
                f"{self.mark_path} is missing, so the log cannot be checked for completeness (changes cut "
                "from its end, or a log emptied, would go unnoticed); restore the mark from a backup, or "
                "start with --accept-missing-mark (VPR_ACCEPT_MISSING_MARK=1) to load the log as it is"
            )
        logger.warning(
            "%s: loading without its completeness mark (--accept-missing-mark): %d change(s) as the log "
            "holds them; changes lost from its end cannot be detected; the next change writes a new mark",
            self.path,
            had,
        )

    def orphans(self, logged: set[int]) -> list[int]:
        """Ids of feature files in live/feats that no log line refers to (additions written but never
        acknowledged: a crash before their log line), lowest first."""
        feats = self.dir / "feats"
        found = (int(p.stem) for p in feats.glob("*.npz") if p.stem.isdigit()) if feats.is_dir() else ()
        return sorted(i for i in found if i not in logged)

    def append(self, op: dict) -> None:
        """Append one operation and move the mark on to it, durably, before returning (the acknowledgement
        point). A new or emptied log starts with the format header. When any of it cannot be written (a
        full disk, an unwritable mark) the log is cut back to where it was and StorageError raised: a
        change that was not acknowledged leaves no line, so the next change takes its sequence number
        and a restart loads. Should even the cut fail, the log refuses every later append (the line it
        could not remove may be replayed on restart, as an answer lost in transit would be)."""
        if self.failed is not None:
            raise StorageError(self.failed)
        self.dir.mkdir(parents=True, exist_ok=True)
        exists = self._check_file()
        self._cut_torn_tail()
        mark = self.mark()
        start = self.path.stat().st_size if exists else 0
        # a mark made now covers every line from here on, and the whole log when it is new
        checked_from = 0 if start == 0 else op["seq"]
        try:
            with self.path.open("ab") as f:
                try:
                    if start == 0:
                        f.write(HEADER + b"\n")
                    f.write(encode_record(op) + b"\n")
                    f.flush()
                    os.fsync(f.fileno())
                    if not exists:
                        fsync_path(self.dir)
                    self._write_mark(op, mark, checked_from)
                except (OSError, StorageError):
                    if self._marked(op):  # the new mark is in place (only its folder's fsync failed)
                        logger.warning(
                            "%s: the mark's folder could not be fsync'd; the change stands", self.path
                        )
                        return
                    self._cut_back(f, start)  # no part of an unacknowledged change stays behind
                    raise
        except OSError as exc:
            raise StorageError.of(self.path, exc) from None

    def _marked(self, op: dict) -> bool:
        """Whether the mark on disk records op (its rename went through though a later step failed)."""
        try:
            mark = self.mark()
        except VprIndexError:
            return False
        return mark is not None and mark["seq"] == int(op["seq"])

    def _cut_back(self, f, size: int) -> None:
        """Truncate the log to size after a failed append (no disk space is needed to shrink a file)."""
        try:
            os.ftruncate(f.fileno(), size)  # the file's own descriptor: nothing buffered is left to write
        except OSError as exc:
            self.failed = (
                f"{self.path}: a change that could not be acknowledged could not be cut off the log either "
                f"({exc.strerror or exc}); no change is taken until the service or command is restarted"
            )
            logger.error("%s", self.failed)
            return
        try:  # the next append's fsync makes the cut durable if this one cannot
            os.fsync(f.fileno())
        except OSError:
            pass

    def _cut_torn_tail(self) -> None:
        """Truncate an unterminated last line (left by a crash mid-append) so the next line starts clean."""
        if not self.path.is_file() or self.path.stat().st_size == 0:
            return
        with self.path.open("r+b") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) == b"\n":
                return
            f.seek(0)
            keep = f.read().rfind(b"\n") + 1
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
        logger.warning("%s: cut a torn last line (an unacknowledged write) at byte %d", self.path, keep)

    def features_path(self, image_id: int) -> Path:
        return self.dir / "feats" / f"{image_id}.npz"

    def image_path(self, image_id: int, ext: str) -> Path:
        return self.dir / "images" / f"{image_id}.{ext}"

    def save_image(self, path: Path, data: bytes) -> None:
        """The uploaded bytes of an addition, durable before its log line."""
        write_durable(path, data)

    def save_features(self, image_id: int, features: ImageFeatures) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **features.to_arrays())
        write_durable(self.features_path(image_id), buf.getvalue())

    def load_features(self, image_id: int) -> ImageFeatures:
        path = self.features_path(image_id)
        try:
            with np.load(path, allow_pickle=False) as z:
                return ImageFeatures.from_arrays({k: z[k] for k in z.files})
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise VprIndexError(f"{path}: features of added image {image_id} unreadable ({exc})") from None

    def unfolded(self) -> tuple[int, int, int]:
        """(additions, removals, the highest sequence number) of the log lines not yet folded into the
        version, read leniently (for `vpr index`, which only needs to know whether there are any)."""
        adds = removes = 0
        top = self.folded_seq
        for op in self.replay():
            adds += op["op"] == "add"
            removes += op["op"] == "remove"
            top = max(top, int(op["seq"]))
        return adds, removes, top

    def highest(self) -> tuple[int, int]:
        """(the highest sequence number, the highest added image id; -1 when none) of any line of the log,
        folded or not, read leniently: a damaged line is skipped (a rebuild that discards the log needs
        only these, so that it never reuses a sequence number or an id)."""
        seq, image_id = self.folded_seq, -1
        try:
            mark = self.mark()
        except VprIndexError:
            mark = None
        if mark is not None:
            seq, image_id = max(seq, mark["seq"]), mark["next_id"] - 1
        lines = self.path.read_bytes().split(b"\n") if self.path.is_file() else []
        for line in lines:
            try:
                op = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if not isinstance(op, dict):
                continue
            if isinstance(op.get("seq"), int):
                seq = max(seq, op["seq"])
            if op.get("op") == "add" and isinstance(op.get("id"), int):
                image_id = max(image_id, op["id"])
        return seq, image_id

    def reset(self) -> None:
        """Empty the log after compaction (the folded sequence number guards against a crash before this)."""
        if self.path.is_file():
            write_durable(self.path, b"")

    def keep_after(self, seq: int) -> None:
        """The log rewritten (atomically, durably) with only its lines after seq: what a compaction folded
        up to seq leaves of it (nothing when no change came after). Called under the writer's lock."""
        if not self._check_file():
            return
        rest = [op for op in self.replay() if int(op["seq"]) > seq]
        write_durable(
            self.path, b"".join(line + b"\n" for line in [HEADER, *map(encode_record, rest)]) if rest else b""
        )


OPS = ("add", "remove")
WAL_FORMAT = 2  # 2: a header line, and every record carries its CRC-32 (1: no header, crc optional)
HEADER = json.dumps({"format": "vpr-wal", "version": WAL_FORMAT}, separators=(",", ":")).encode()


def is_header(line: bytes) -> bool:
    """Whether a log line is the format header that a log of format 2 starts with."""
    try:
        head = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False
    return isinstance(head, dict) and head.get("format") == "vpr-wal"


def encode_record(op: dict) -> bytes:
    """One log line: the operation's JSON with a CRC-32 of that JSON (without the crc key)."""
    body = json.dumps(op, separators=(",", ":"), sort_keys=True)
    return json.dumps(
        {**op, "crc": zlib.crc32(body.encode())}, separators=(",", ":"), sort_keys=True
    ).encode()


def parse_record(line: bytes, where: str, require_crc: bool = False, crc_from: int | None = None) -> dict:
    """The operation of one log line; VprIndexError naming where for anything malformed or failing its CRC.
    A line without a crc is accepted only from a log of format 1 (written before checksums; require_crc
    False) and below crc_from (the sequence number from which the log's mark requires them), so that a
    damaged key name or a deleted format line cannot switch the check off."""
    recover = (
        "the log is damaged; restore INDEX/live/wal.log from a backup, or delete that line to drop "
        "the change it records"
    )
    try:
        op = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise VprIndexError(f"{where} is corrupt (not JSON); {recover}") from None
    if not isinstance(op, dict):
        raise VprIndexError(f"{where} is corrupt (not an operation); {recover}")
    crc = op.pop("crc", None)
    body = json.dumps(op, separators=(",", ":"), sort_keys=True).encode()
    if crc is None and require_crc:
        raise VprIndexError(f"{where} has no checksum; {recover}")
    if crc is not None and crc != zlib.crc32(body):
        raise VprIndexError(f"{where} fails its checksum; {recover}")
    seq, kind, image_id = op.get("seq"), op.get("op"), op.get("id")
    if not (is_int(seq, 1, MAX_ID) and is_int(image_id, 0, MAX_ID)) or kind not in OPS:
        raise VprIndexError(
            f"{where} is corrupt (needs integer seq from 1 and id from 0, both to {MAX_ID}, op add or "
            f"remove); {recover}"
        )
    if crc is None and crc_from is not None and seq >= crc_from:
        raise VprIndexError(f"{where} has no checksum; {recover}")
    if kind == "add" and not isinstance(op.get("row"), dict):
        raise VprIndexError(f"{where} is corrupt (an add without its row); {recover}")
    return op
