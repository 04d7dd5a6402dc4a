"""vpr: visual place recognition retrieval (BoVW, VLAD, RANSAC re-ranking, evaluation, service)."""

__version__ = "0.1.0"
