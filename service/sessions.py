"""Sequence matching in the service: one database-side matcher shared by every request, and the open
streaming sessions (POST /v1/sessions), each holding only its last L similarity rows."""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass, field

from fastapi import HTTPException

from vpr.sequence import SequenceMatcher, SequenceStream


@dataclass
class Session:
    length: int  # frames matched together
    stream: SequenceStream | None = None  # bound to the matcher on its first frame
    lock: threading.Lock = field(default_factory=threading.Lock)  # its frames are matched one at a time
    last_used: float = field(default_factory=time.monotonic)


class Sessions:
    """Open sessions (at most max_sessions; one idle for ttl_s is closed) and the current matcher."""

    def __init__(self, max_sessions: int, ttl_s: float):
        self.max_sessions, self.ttl_s = max_sessions, ttl_s
        self._lock = threading.Lock()
        self._open: dict[str, Session] = {}
        self._matcher: SequenceMatcher | None = None
        self._matched: tuple | None = None  # (version, positions) the matcher was built for

    def matcher(self, index) -> SequenceMatcher:
        """The matcher of the index as it is now (call under the index's read lock): built on first use,
        built again when additions have grown the database or a compaction made a new version (removals
        are left out at answer time)."""
        key = (index.version, len(index.latlon))  # a compaction renumbers positions: a new version
        with self._lock:
            if self._matcher is None or self._matched != key:
                self._matcher, self._matched = SequenceMatcher.for_index(index), key
            return self._matcher

    def open(self, length: int) -> tuple[str, Session]:
        with self._lock:
            self._expire()
            if len(self._open) >= self.max_sessions:
                raise HTTPException(
                    429,
                    f"too many open sessions ({self.max_sessions}): close one (DELETE /v1/sessions/ID) or "
                    f"wait until one has been idle for {self.ttl_s:g} s",
                    headers={"Retry-After": str(max(1, round(self.ttl_s / 10)))},
                )
            sid = secrets.token_urlsafe(12)
            session = self._open[sid] = Session(length)
            return sid, session

    def get(self, sid: str) -> Session:
        """The open session sid (404 otherwise). Looking it up does not renew it: only an answered frame
        does (touch), so frames that fail (an empty upload, a bad image) cannot hold a session open."""
        with self._lock:
            self._expire()
            session = self._open.get(sid)
            if session is None:
                raise HTTPException(
                    404, f"no open session {sid!r} (closed, idle for over {self.ttl_s:g} s, or never opened)"
                )
            return session

    def touch(self, session: Session) -> None:
        """A frame of session was answered: its idle time starts again."""
        with self._lock:
            session.last_used = time.monotonic()

    def close(self, sid: str) -> None:
        with self._lock:
            if self._open.pop(sid, None) is None:
                raise HTTPException(404, f"no open session {sid!r}")

    def __len__(self) -> int:
        with self._lock:
            self._expire()
            return len(self._open)

    def _expire(self) -> None:
        now = time.monotonic()
        for sid in [s for s, v in self._open.items() if now - v.last_used > self.ttl_s]:
            del self._open[sid]

    def frame_stream(self, session: Session, index) -> tuple[SequenceStream, bool]:
        """(the session's stream on the current matcher, whether it had to start again because
        additions changed the database since its last frame)."""
        matcher = self.matcher(index)
        old = session.stream
        if old is not None and old.matcher is matcher:
            return old, False
        session.stream = matcher.stream(session.length)
        return session.stream, old is not None and old.frames > 0
