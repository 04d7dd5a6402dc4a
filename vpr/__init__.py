"""vpr: visual place recognition retrieval (BoVW, VLAD, a learned global descriptor, RANSAC re-ranking,
evaluation, service).

The Python API (see README, "Python"): `vpr.read_dataset`, `vpr.build`, `vpr.open` -> `vpr.Index`
(`query`, `add`, `remove`, `images`), `vpr.evaluate`, and the types of a query's answer (`Result`, `Match`,
`Estimate`). These names are public (`__all__`); the modules behind them may change. They load on first
use, so `import vpr` (and the CLI's --help) stays fast.
"""

import os as _os

__version__ = "0.1.0"

# Thread pools that busy-wait after their work steal the two cores from the next stage of a query (numpy's
# OpenBLAS after a matching product slowed the XFeat that followed from 23 to 44 ms, README "Benchmarks"):
# they sleep at once instead. Read when numpy and faiss load, so set before them; a caller's own value wins.
_os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__all__ = [
    "Dataset",
    "Estimate",
    "Index",
    "Match",
    "Result",
    "VprError",
    "__version__",
    "build",
    "evaluate",
    "open",
    "read_dataset",
]


def __getattr__(name: str):
    if name in __all__ and name != "__version__":
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'vpr' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
