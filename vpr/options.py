"""The options of a query: everything the pipeline decides after the search that is not in the index's
files, in one `query` section with its `default_conf`.

Resolved per query from three layers: these defaults, the index's recorded ones (`vpr index --set
'{"query": ...}'`, kept in its manifest), and the call's own (`vpr query/eval --set '{"query": ...}'`, the
service's form field `options`). Changing one never means rebuilding or re-extracting anything;
`vpr eval` records what it used in results.json, and `python -m bench.run sweep` tries values on cached
indexes.

- fusion: the `fused` method's weighted reciprocal-rank fusion (vpr.fusion): each stream's weight, its
  constant k (plain_k without the learned stream: BoVW and VLAD equal), the depth every stream is fused at.
- bovw_max_postings: the BoVW search's longest posting list walked (vpr.bovw).
- decisive_ratio, consistent_m: when a verified candidate may move to the top, and which verified
  matches support one position (vpr.rerank).
- tiebreak: XFeat among the learned descriptor's near-ties (vpr.tiebreak): the first `candidates`, the
  margin in standard deviations, the inliers a winner needs, whether the query's XFeat starts beside
  verification (`overlap`) when the retrieval order already shows near-ties.
- verification: matching and RANSAC (vpr.verify).
- pose: a pose query's candidates, PnP threshold and inliers, the focal-length prior (vpr.pose).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from types import SimpleNamespace

from . import kinds
from .errors import FLAG_RULE, ConfigError, check_rules, int_rule, is_number, number_rule, one_of_rule, shown
from .pose import default_conf as pose_default
from .registry import merge
from .verify import default_conf as verify_default
from .verify import resolve_mode, verify_conf

# the streams `fused` can fuse: BoVW and every global descriptor kind (vpr.kinds); "netvlad" is accepted
# for "learned" (the method's name before 0.9)
STREAMS = ("bovw", *kinds.KINDS)
ALIASES = dict(kinds.KINDS.aliases)

TOP_K = 10  # matches answered by default
SHORTLIST = 50  # candidates verified by default
default_conf = {
    # measured reliability (README, "Quality"): on real photos the learned descriptor is far ahead, so the
    # local-feature streams only break its near-ties (a small k makes the top ranks dominate); without it
    # (--no-cnn) BoVW and VLAD weigh the same with the classic k (Cormack et al. 2009)
    # (each kind's weight is its registry entry's)
    "fusion": {
        "weights": {"bovw": 0.1, **{name: kind.weight for name, kind in kinds.KINDS.items()}},
        "k": 10,
        "plain_k": 60,
        "depth": 100,
    },
    # the BoVW search leaves out the query's words whose posting lists are longer (0: none left out):
    # 2 of 65,536 words at 100k images, 9% at 300k, 64% at 1M, where they were 90% of the walk's time and
    # lost no query (README, "Scale-out")
    "bovw_max_postings": 2000,
    "decisive_ratio": 1.5,  # a verified candidate's inliers >= this times every rival's
    "consistent_m": 50.0,  # verified matches within this distance of the best one support it
    # overlap: the tie-break's work (the query's XFeat, the near-ties' inliers) starts beside verification
    # when the retrieval order has near-ties, on the core that verification (one thread) leaves idle: the
    # same answers, near-tie queries 3-22% sooner, and no work wasted on the real sets (README, "Benchmarks")
    # evidence: a near-tie's count of XFeat matches that agree on one displacement (in a box of side window
    # times the XFeat images' longer side; no sampling: no seed changes a decision), or `ransac`, MAGSAC's
    # inliers, where a promotion must also hold in `fits` fits (README, "Retrieval methods": 5 seeds changed
    # 134 of Nordland's 687 decisions that way, the displacement none, at a higher R@1 on every set); ratio:
    # a promotion needs more than ratio times the top-1's count
    "tiebreak": {
        "enabled": True,
        "candidates": 5,
        # chosen by leave-one-set-out (`bench.run holdout --swapped`): 2 on 6 of the 7 folds and on all
        # the sets, Nordland's halves +125 -8 and +67 -3 held out against +90 -9 and +50 -2 at 1
        "margin_sigma": 2.0,
        "min_inliers": 12,
        "evidence": "displacement",
        "window": 0.05,
        "fits": 3,
        "ratio": 1.2,
        "overlap": True,
    },
    # a verified candidate, or a near-tie, moves up only when its evidence is significant against the
    # index's own null (vpr.calibrate, measured when it was built): fewer than false_alarms candidates of
    # other places expected to reach it among the query's tests; an index without a calibration keeps
    # the constants (verification.min_inliers, tiebreak.min_inliers), and so does enabled false
    "significance": {"enabled": True, "false_alarms": 1.0, "tiebreak": False},
    "verification": dict(verify_default),
    # a pose query against a model-backed index (vpr.pose): PnP on the matches to the best candidates
    "pose": dict(pose_default),
}

# every option's type and range (README, "Query options"); the upper bounds bound what a query may cost,
# since any anonymous request can set them (pose iterations run once per focal step searched)
RULES = {
    "fusion.k": number_rule(0, 1e6, open_lo=True, closed_hi=True),
    "fusion.plain_k": number_rule(0, 1e6, open_lo=True, closed_hi=True),
    "fusion.depth": int_rule(1, 1000),
    "bovw_max_postings": int_rule(0, 100_000_000),
    "decisive_ratio": number_rule(1, 1e6, closed_hi=True),
    "consistent_m": number_rule(0, 1e7, closed_hi=True),
    "tiebreak.enabled": FLAG_RULE,
    "tiebreak.overlap": FLAG_RULE,
    "tiebreak.candidates": int_rule(2, 50),
    "tiebreak.margin_sigma": number_rule(0, 100),
    "tiebreak.min_inliers": int_rule(1, 100_000),
    "tiebreak.evidence": one_of_rule(("displacement", "ransac")),
    "tiebreak.window": number_rule(0, 1, open_lo=True, closed_hi=True),
    "tiebreak.fits": int_rule(1, 20),
    "tiebreak.ratio": number_rule(1, 100, closed_hi=True),
    "significance.enabled": FLAG_RULE,
    "significance.false_alarms": number_rule(0, 1e6, open_lo=True, closed_hi=True),
    "significance.tiebreak": FLAG_RULE,
    "pose.candidates": int_rule(1, 50),
    "pose.threshold_px": number_rule(0, 100, open_lo=True, closed_hi=True),
    "pose.min_inliers": int_rule(4, 100_000),
    "pose.iterations": int_rule(1, 10_000),
    "pose.focal_prior": number_rule(0, 10, open_lo=True, closed_hi=True),
    "pose.focal_search": FLAG_RULE,
}
MAX_DEPTH = 8  # nesting of a call's options: the sections are at most 3 deep


def canonical(overrides: dict | None) -> dict:
    """overrides with the old stream name (netvlad) in fusion weights spelled the new way."""
    out = copy.deepcopy(overrides or {})
    weights = out.get("fusion", {}).get("weights") if isinstance(out.get("fusion"), dict) else None
    if isinstance(weights, dict):
        out["fusion"]["weights"] = {ALIASES.get(k, k): v for k, v in weights.items()}
    return out


@dataclass(frozen=True)
class QueryOptions:
    """One query's resolved options (see the module); `conf` is the plain section, as recorded."""

    conf: dict
    verification: SimpleNamespace = field(repr=False)  # vpr.verify's options, its mode resolved
    _index_facts: tuple = field(default=(0, False), repr=False, compare=False)  # for with_overrides

    @property
    def fusion(self) -> dict:
        return self.conf["fusion"]

    @property
    def tiebreak(self) -> dict:
        return self.conf["tiebreak"]

    @property
    def pose(self) -> dict:
        return self.conf["pose"]

    @property
    def significance(self) -> dict:
        return self.conf["significance"]

    @property
    def decisive_ratio(self) -> float:
        return float(self.conf["decisive_ratio"])

    @property
    def bovw_max_postings(self) -> int:
        return int(self.conf["bovw_max_postings"])

    @property
    def consistent_m(self) -> float:
        return float(self.conf["consistent_m"])

    @property
    def min_inliers(self) -> int:
        return int(self.verification.min_inliers)

    def with_overrides(self, overrides: dict | None) -> QueryOptions:
        """These options with a call's overrides applied (self when there are none)."""
        return self if not overrides else resolve(self.conf, overrides, index_facts=self._index_facts)


def check(conf: dict) -> dict:
    """conf, once every value is one its step accepts (ConfigError naming the key `query.KEY` otherwise)."""
    try:
        check_rules(conf, RULES)
    except ConfigError as exc:
        raise ConfigError(f"query.{exc}") from None
    weights = conf["fusion"]["weights"]
    if not isinstance(weights, dict):
        raise ConfigError(f"query.fusion.weights must be an object of stream weights, got {weights!r}")
    for name, w in weights.items():
        if name not in STREAMS:
            raise ConfigError(f"unknown query.fusion.weights stream {name!r}; valid: {sorted(STREAMS)}")
        if not is_number(w, 0) or w > 1e6:
            raise ConfigError(f"query.fusion.weights.{name} must be a number from 0 to 1e6, got {shown(w)}")
    if weights and not any(w > 0 for w in weights.values()):
        raise ConfigError(
            "query.fusion.weights are all 0, so every fused score would be 0; give one stream a weight above 0"
        )
    if not isinstance(conf["verification"], dict):
        raise ConfigError(f"query.verification must be an object, got {conf['verification']!r}")
    try:
        verify_conf(conf["verification"])
    except ConfigError as exc:
        raise ConfigError(f"query.{exc}" if str(exc).startswith("verification.") else str(exc)) from None
    return conf


def depth(value, limit: int = MAX_DEPTH) -> int:
    """How deeply value's objects and lists nest (counted up to limit + 1, never recursing past it)."""
    stack, deepest = [(value, 1)], 0
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list)):
            deepest = max(deepest, d)
            if d > limit:
                return d
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def resolve(*layers: dict | None, index_facts: tuple[int, bool] = (0, False)) -> QueryOptions:
    """The options of default_conf with each layer's overrides applied in turn (unknown keys fail with the
    valid ones); index_facts (vocabulary words, stored descriptors) resolve the verification mode `auto`."""
    conf = default_conf
    for layer in layers:
        conf = merge(conf, canonical(layer), "query")
    check(conf)
    verification = verify_conf(conf["verification"])
    verification.mode = resolve_mode(verification.mode, *index_facts)
    return QueryOptions(conf, verification, index_facts)
