"""Logging set-up shared by the CLI, the indexer and the service."""

import logging
import os

logger = logging.getLogger("vpr")


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr with a compact format; `VPR_LOG_LEVEL` overrides the level."""
    level = os.environ.get("VPR_LOG_LEVEL", "DEBUG" if verbose else "INFO").upper()
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(
            logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%H:%M:%S")
        )
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
