"""The shortlist stage: the k best database images of one retrieval method (BoVW, a global descriptor
kind by ANN or exact search, or their rank fusion), best first, and why a shortlist came back empty."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kinds
from .errors import ConfigError
from .fusion import rrf
from .index import Index
from .index.describe import QueryFeatures
from .options import QueryOptions
from .tiebreak import SPREAD_DEPTH

# bovw, every global descriptor kind (vpr.kinds: vlad, learned, ...) on its own, and their fusion
METHODS = ("bovw", *kinds.KINDS, "fused")
# older names a method is still accepted under (said once in --help): the learned descriptor was "netvlad"
METHOD_ALIASES = dict(kinds.KINDS.aliases)
STAGES = ("exact", "ann")
Prior = tuple[float, float, float]  # (lat, lon, radius m): only database images within the radius


@dataclass
class Shortlist:
    """The best database images of one retrieval method, best first: their scores and positions
    (`Index.ids_of` names them), and the spread (standard deviation) of the query's SPREAD_DEPTH best
    learned similarities over the whole database when the search already had them (None: the tie-break
    computes it). Unpacks as (scores, positions)."""

    scores: np.ndarray
    positions: np.ndarray
    learned_spread: float | None = None

    def __iter__(self):
        yield from (self.scores, self.positions)

    def __len__(self) -> int:
        return len(self.positions)


def supported_methods(index) -> tuple[str, ...]:
    """The methods an index answers: bovw, each kind it holds (a model kind needs its folder), fused."""
    return ("bovw", *index.kinds, "fused")


def method_name(method: str) -> str:
    """The method's current name (an alias such as netvlad -> learned); ConfigError for an unknown one."""
    method = METHOD_ALIASES.get(method, method)
    if method not in METHODS:
        valid = ",".join([*METHODS, *METHOD_ALIASES])
        raise ConfigError(f"unsupported method {method!r} not in {{{valid}}}")
    return method


def _no_kind(kind: str, index: Index) -> str:
    """Why a query of an index cannot use a descriptor kind, and what to do."""
    if kind == "learned":
        return "this index has no learned descriptors (it was built with --no-cnn); rebuild it without"
    return (
        f"this index has no {kind} descriptors (it holds {', '.join(index.kinds)}); "
        f"rebuild it with --kinds learned,{kind}"
    )


def search_kind(
    index: Index, kind: str, qf: QueryFeatures, k: int, stage: str, prior: Prior | None
) -> Shortlist:
    """The k best database images by one global descriptor kind."""
    v = qf.vector(kind)
    if v is None:
        raise ConfigError(_no_kind(kind, index))
    if kind == "vlad" and len(qf.kpts) == 0:
        return Shortlist(np.zeros(0, np.float32), np.zeros(0, np.int64))
    scores, pos = index.global_search(kind, v, k, stage, prior)
    spread = None
    if kind == "learned" and prior is None and (k >= SPREAD_DEPTH or len(scores) >= len(index)):
        spread = float(np.std(scores[:SPREAD_DEPTH]))  # over the whole database, as the tie-break needs
    return Shortlist(scores, pos, spread)


def fused(
    index: Index, qf: QueryFeatures, k: int, stage: str, prior: Prior | None, opts: QueryOptions
) -> Shortlist:
    """BoVW and every kind of the index (VLAD, its model kinds) fused by rank, each fusion.depth deep
    whatever k, so the order never depends on how deep the shortlist goes: a k beyond what the fusion
    ranks is filled from the leading stream's deeper candidates, after the fused ones."""
    fusion = opts.fusion
    depth = int(fusion["depth"])
    streams = {"bovw": index.bovw_search(qf.words, depth, prior, opts.bovw_max_postings)[1]}
    spread = None
    models = list(qf.descriptors)  # the index's model kinds, in vpr.kinds' order (describe)
    for kind in ("vlad", *models):
        found = search_kind(index, kind, qf, depth, stage, prior)
        streams[kind] = found.positions
        spread = found.learned_spread if kind == "learned" else spread
    weighted = bool(models)  # without a model kind: plain RRF, BoVW and VLAD equal
    weights = [fusion["weights"][m] for m in streams] if weighted else None
    if weights is not None and not any(w > 0 for w in weights):
        raise ConfigError(
            f"query.fusion.weights of {', '.join(streams)} (the streams this index fuses) are all 0, so "
            "every fused score would be 0; give one a weight above 0"
        )
    s, pos = rrf(list(streams.values()), fusion["k"] if weighted else fusion["plain_k"], weights)
    if k > len(pos):  # deeper than the fusion ranks: the leading stream's next candidates, after them
        lead = models[0] if weighted else "vlad"
        deeper = search_kind(index, lead, qf, k, stage, prior).positions
        extra = deeper[~np.isin(deeper, pos)][: k - len(pos)]
        floor = float(s[-1]) if len(s) else 0.0
        s = np.concatenate([s, np.linspace(floor, 0.0, len(extra) + 1, dtype=np.float32)[1:]])
        pos = np.concatenate([pos, extra])
    return Shortlist(s[:k], pos[:k], spread)


def shortlist(
    index: Index,
    qf: QueryFeatures,
    method: str,
    k: int,
    stage: str,
    prior: Prior | None,
    opts: QueryOptions,
) -> Shortlist:
    """The k best database images by one retrieval method (a name or an alias), best first."""
    method = method_name(method)
    if stage not in STAGES:
        raise ConfigError(f"unsupported stage {stage!r} not in {{{','.join(STAGES)}}}")
    if method == "bovw":
        return Shortlist(*index.bovw_search(qf.words, k, prior, opts.bovw_max_postings))
    if method == "fused":
        return fused(index, qf, k, stage, prior, opts)
    return search_kind(index, method, qf, k, stage, prior)


def why_empty(qf: QueryFeatures, method: str, prior: Prior | None) -> str:
    """Why a shortlist came back empty, in the words a user can act on."""
    if prior is not None:
        lat, lon, radius = prior
        return f"no database image within {radius:g} m of the prior ({lat:.6f}, {lon:.6f})"
    if len(qf.kpts) == 0 and (not qf.descriptors or method in ("bovw", "vlad")):
        return f"the query has no local features, which method {method} needs"
    return (
        "no database image shares a visual word with the query" if method == "bovw" else "the index is empty"
    )
