"""Logging set-up shared by the CLI, the indexer and the service."""

import logging
import os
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
