"""Logging set-up shared by the CLI, the indexer and the service."""

import logging
import os
import re
import sys

logger = logging.getLogger("vpr")


class _Stderr(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a record is emitted, not the stream of the set-up call
    (a test harness or a notebook may swap and close it in between)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr with a compact format; `VPR_LOG_LEVEL` overrides the level."""
    level = os.environ.get("VPR_LOG_LEVEL", "DEBUG" if verbose else "INFO").upper()
    if not logger.handlers:
        handler = _Stderr()
        handler.setFormatter(
            logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%H:%M:%S")
        )
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


_INVISIBLE = re.compile("[\x00-\x1f\x7f-\x9f\u061c\u200b-\u200f\u202a-\u202e\u2060-\u2069\ufeff]")


def visible(text: str) -> str:
    """text with control and bidirectional formatting characters shown as <U+XXXX>: an uploaded name
    such as U+202E + 'gpj.exe' cannot reorder or hide what a terminal shows (names in JSON stay raw)."""
    return _INVISIBLE.sub(lambda m: f"<U+{ord(m.group()):04X}>", text)
