"""vpr: visual place recognition retrieval (BoVW, VLAD, a learned global descriptor, RANSAC re-ranking,
evaluation, service).

The Python API (see README, "Python"): `vpr.read_dataset`, `vpr.build`, `vpr.open` -> `vpr.Index`
(`query`, `add`, `remove`, `images`), `vpr.evaluate`, and the types of a query's answer (`Result`, `Match`,
`Estimate`). These names are public (`__all__`); the modules behind them may change. They load on first
use, so `import vpr` (and the CLI's --help) stays fast.
"""

__version__ = "0.1.0"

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
