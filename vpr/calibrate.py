"""Evidence measured against a null: a-contrario gates (Desolneux, Moisan and Morel) for re-ranking, fitted
on the index's own images when it is built, and the tail fit that loop closure's stream gate shares.

A verified candidate should move over the retrieval order only when its evidence could not have come from
an image of another place. The index knows what such evidence looks like on its own data: at build time,
`SAMPLE` database images are queries (leave-one-out) against `NEGATIVES` images each that cannot be their
place (farther than NULL_M with positions, another place label with labels, else any other image), drawn
from the lower half of the query's learned ranking, and their RootSIFT inliers and XFeat displacement
counts are the null. Its upper tail above the 90th percentile is fitted by an exponential (peaks over a
threshold); at query time a candidate's evidence is significant when the expected number of candidates
of other places reaching it among the query's tests (the candidates verified, or the tie-break's
near-ties) is below `query.significance.false_alarms`. The manifest keeps each null's tail (`calibration`),
and `vpr index` says what it implies. A repetitive scene (a corridor, a facade of identical windows) has a
high null, and re-ranking abstains there unless its evidence clears it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from . import geo

SAMPLE = 64  # database images queried leave-one-out
NEGATIVES = 4  # null images per query
NULL_M = 200.0  # with positions, a null image is at least this far from its query
MIN_NULL = 20  # a null with fewer values cannot estimate a tail
NULL_QUANTILE = 0.9  # the tail is fitted above this quantile


QUANTILES = (0.5, 0.6, 0.7, 0.8)  # below the tail, the null's own quantiles


@dataclass(frozen=True)
class Tail:
    """A null: P(X >= k) = above * exp(-(k - u) / b) for k >= u (its tail), its quantiles below."""

    values: int
    u: float  # the NULL_QUANTILE quantile
    b: float  # the mean excess over u
    above: float  # the fraction of the null above u
    quantiles: tuple[float, ...] = ()  # at QUANTILES

    @classmethod
    def fit(cls, values) -> Tail | None:
        """The null of values, or None for fewer than MIN_NULL."""
        x = np.asarray(values, float)
        if len(x) < MIN_NULL:
            return None
        u = float(np.quantile(x, NULL_QUANTILE))
        excess = x[x > u] - u
        below = tuple(float(np.quantile(x, q)) for q in QUANTILES)
        return cls(len(x), u, float(excess.mean()) if len(excess) else 1.0, len(excess) / len(x), below)

    def gate(self, tests: int, false_alarms: float) -> float:
        """The smallest evidence k with tests x P(X >= k) <= false_alarms: in the exponential tail when
        each test may pass with less than the tail's share, else the null's quantile at 1 - false_alarms /
        tests (interpolated; 0 when more than half the null may pass: the null then rules out nothing)."""
        p = false_alarms / max(tests, 1)
        if p < self.above or not self.quantiles:
            return self.u + self.b * float(np.log(max(self.above / p, 1.0)))
        if p > 1 - QUANTILES[0]:
            return 0.0
        return float(np.interp(1 - p, [*QUANTILES, NULL_QUANTILE], [*self.quantiles, self.u]))

    def record(self) -> dict:
        """As the manifest keeps it (JSON)."""
        return {**asdict(self), "quantiles": list(self.quantiles)}

    @classmethod
    def of(cls, record: dict | None) -> Tail | None:
        if not record:
            return None
        return cls(**{**record, "quantiles": tuple(record.get("quantiles", ()))})


def null_pairs(
    n: int, latlon: np.ndarray | None, places: list | None, learned: np.ndarray | None, seed: int = 0
) -> list[tuple[int, int]]:
    """(query, null image) positions: SAMPLE queries spread over the n images, NEGATIVES each drawn from
    the lower half of the query's learned ranking among the images that cannot be its place."""
    rng = np.random.default_rng(seed)
    queries = np.unique(np.linspace(0, n - 1, min(n, SAMPLE)).astype(int)) if n > 1 else []
    out = []
    for q in queries.tolist() if len(queries) else []:
        ok = np.ones(n, bool)
        ok[q] = False
        if latlon is not None and np.isfinite(latlon[q]).all():
            with np.errstate(invalid="ignore"):
                ok &= geo.haversine_m(latlon[q, 0], latlon[q, 1], latlon[:, 0], latlon[:, 1]) > NULL_M
        elif places is not None and places[q] not in (None, ""):
            ok &= np.array([p != places[q] for p in places])
        eligible = np.flatnonzero(ok)
        if learned is not None and len(eligible) > 1:
            order = eligible[np.argsort(-(learned[eligible] @ learned[q]), kind="stable")]
            eligible = order[len(order) // 2 :]
        if len(eligible):
            drawn = rng.choice(eligible, min(NEGATIVES, len(eligible)), replace=False)
            out += [(q, int(d)) for d in np.sort(drawn)]
    return out


def calibrate(
    pairs: list[tuple[int, int]],
    verified: Callable[[int, int], int],
    xfeat: Callable[[int, int], int] | None,
) -> dict | None:
    """The manifest's `calibration`: each evidence's null tail over pairs (verified(q, d): RootSIFT
    inliers; xfeat(q, d): the tie-break's count, None without XFeat); None when the null is too small."""
    rootsift = Tail.fit([verified(q, d) for q, d in pairs])
    if rootsift is None:
        return None
    tail = Tail.fit([xfeat(q, d) for q, d in pairs]) if xfeat is not None else None
    return {
        "pairs": len(pairs),
        "verification": rootsift.record(),
        "xfeat": tail.record() if tail is not None else None,
    }


def describe(
    calibration: dict | None, tests: int, tiebreak_tests: int, false_alarms: float, tiebreak: bool
) -> str:
    """What a calibration implies at these tests and false alarms, for `vpr index`'s log (tiebreak: whether
    the near-ties' gate is on by default)."""
    if not calibration:
        return "re-ranking not calibrated (too few images for a null): its constants decide"
    v, x = Tail.of(calibration["verification"]), Tail.of(calibration.get("xfeat"))
    out = (
        f"re-ranking calibrated on {calibration['pairs']} pairs of the index's images that cannot be the same "
        f"place (each other's lower half; farther than {NULL_M:g} m or another place label where known): a "
        f"verified candidate moves up with >= {v.gate(tests, false_alarms):.0f} inliers (the null's 90th "
        f"percentile {v.u:.0f}), fewer than {false_alarms:g} false promotion(s) expected a query"
    )
    if x is not None:
        near = f"{x.gate(tiebreak_tests, false_alarms):.0f} XFeat matches"
        out += (
            f"; a near-tie with >= {near}" if tiebreak else f" (the near-ties' gate, off by default: {near})"
        )
    return out


def measure(
    n: int,
    latlon: np.ndarray | None,
    places: list | None,
    learned: np.ndarray | None,
    local: Callable[[int], tuple],
    xfeat: Callable[[int], tuple] | None,
    xfeat_long_side: float | None,
) -> dict | None:
    """An index's calibration from its images' features (latlon [n, 2] with NaN where unknown, places with
    None where unlabelled: either may say nothing); local(i) -> (kpts, words, desc or None) as stored,
    xfeat(i) -> XFeat's (kpts, desc) (None without), with the default query options' verification and
    tie-break evidence (the displacement, vpr.tiebreak)."""
    from .features.evidence import evidence_count
    from .options import default_conf
    from .verify import OnceWords, verify_conf, verify_pair

    if latlon is not None and not np.isfinite(latlon).all(axis=1).any():
        latlon = None  # no image has a position
    if places is not None and all(p in (None, "") for p in places):
        places = None  # nor a place label
    pairs = null_pairs(n, latlon, places, learned)
    if not pairs:
        return None
    descriptors = local(pairs[0][0])[2] is not None
    vc = verify_conf({**default_conf["verification"], "mode": "descriptors" if descriptors else "words"})

    def verified(q: int, d: int) -> int:
        (kq, wq, dq), (kd, wd, dd) = local(q), local(d)
        words_q = OnceWords.of(wq) if vc.mode == "words" else wq
        return verify_pair(kq, kd, vc, dq, dd, words_q, wd).num_inliers

    count = None
    if xfeat is not None and xfeat_long_side:
        evidence = evidence_count(default_conf["tiebreak"], xfeat_long_side)

        def count(q: int, d: int) -> int:
            return evidence(xfeat(q), xfeat(d))

    out = calibrate(pairs, verified, count)
    if out is not None and out["xfeat"] is not None:
        out["xfeat_window"] = default_conf["tiebreak"]["window"]  # the evidence the xfeat null counts
    return out


def of_index(index) -> dict | None:
    """measure on a loaded index's base images (vpr.index.Index)."""
    n = index.num_base
    learned = index.vectors("learned")[:n] if "learned" in index.kinds else None
    xf = index.xfeat
    return measure(
        n,
        np.asarray(index.latlon[:n], float),
        [r.get("place") for r in index.rows(list(range(n)))],
        None if learned is None else np.asarray(learned, np.float32),
        index.features,
        index.xfeat_features if xf is not None else None,
        xf.options["long_side"] if xf is not None else None,
    )
