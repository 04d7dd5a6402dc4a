"""The index configuration (`DEFAULT`, the named `PRESETS`): what shapes an index on disk, its checks and
its upgrade from older manifests. Each component keeps its own `default_conf` beside it (features, verification,
training); the query-time rules that still live here are the tie-break's (`tiebreak`)."""

from __future__ import annotations

import copy

from .errors import FLAG_RULE, ConfigError, check_rules, int_rule, is_int, number_rule
from .features import RootSIFT, get_extractor
from .registry import Registry

DEFAULT = {
    # resize_max 640, max_keypoints 2000, contrast_threshold 0.01, first_octave 0, double_below 320 px
    # (see RootSIFT)
    "features": {"name": "rootsift", **RootSIFT.default_conf},
    "bovw": {"words": 65536, "sqrt_tf": True, "stop_fraction": 0.0, "train_max_descriptors": 600_000},
    "vlad": {
        "centroids": 64,
        "pca_dim": 256,
        "factory": "auto",
        "nprobe": "auto",
        "train_max_descriptors": 200_000,
    },
    "local": {"store_descriptors": True},
    # the learned global descriptor (method `netvlad`): the default network of vpr.models unless
    # `vpr index --netvlad MODEL`; colour "auto" shows the network grey images when the database is grey
    "global": {"enabled": True, "colour": "auto"},
    # the geometric tie-break among the learned descriptor's near-ties (vpr.tiebreak): XFeat features of
    # every database image (longer side long_side, at most max_keypoints) and the rule's three numbers
    "tiebreak": {
        "enabled": True,
        "long_side": 640,
        "max_keypoints": 1024,
        "candidates": 5,
        "margin_sigma": 1.0,
        "min_inliers": 12,
    },
    # where global descriptors and BoVW vectors are searched: "faiss" (embedded, the default) or "milvus"
    "backend": "faiss",
    "milvus": {
        "uri": None,  # None: a Milvus Lite file INDEX/milvus.db; or http://host:19530 for a server
        "collection": None,  # None: derived from the index directory name
        "index": "auto",  # dense index: FLAT, HNSW, or auto (FLAT below 50k images, HNSW above)
        "hnsw_m": 32,
        "ef_construction": 200,
        "ef": 256,  # HNSW search breadth (>= the number of candidates asked for)
        "batch": 256,  # rows per insert call
    },
    "seed": 0,
}

PRESETS: Registry[dict] = Registry(
    "preset",
    {
        "default": {},
        # quicker indexing of large databases: fewer, coarser features
        "fast": {"features": {"resize_max": 480, "max_keypoints": 1000}},
        # wide-baseline photo collections (tourist photos, large viewpoint change): SIFT's doubled first
        # octave keeps the smallest-scale keypoints, 2-3x the RANSAC inliers for ~4x the extraction time
        "accurate": {"features": {"first_octave": -1, "contrast_threshold": 0.02}},
        # a tiny database (tens of images): a small vocabulary it can train itself
        "small": {"bovw": {"words": 4096}, "vlad": {"centroids": 32}},
    },
)


def merge(base: dict, override: dict) -> dict:
    """Recursive dict merge; override's keys must exist in base (typos fail loudly)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if key not in out:
            raise ConfigError(f"unknown configuration key {key!r}; valid: {sorted(out)}")
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out[key], dict) else value
    return out


# what builds made before these options were recorded in the manifest used (OpenCV's doubled octave)
LEGACY_FEATURES = {"rootsift": {"contrast_threshold": 0.02, "first_octave": -1}}


def upgrade(conf: dict) -> dict:
    """An index manifest's configuration with the options older versions did not record filled in
    with the values those versions used, so their queries are extracted the way the index was."""
    legacy = LEGACY_FEATURES.get(conf["features"]["name"], {})
    # before the learned descriptor was a default, an index had one only when built with --netvlad
    glob = conf.get("global", {"enabled": False, "colour": False})
    # before the tie-break, an index had no XFeat features
    tiebreak = conf.get("tiebreak", {**DEFAULT["tiebreak"], "enabled": False})
    return {**conf, "features": {**legacy, **conf["features"]}, "global": glob, "tiebreak": tiebreak}


def _text_or_null(what: str):
    return lambda v: v is None or (isinstance(v, str) and v != ""), f"{what} or null"


# what each value may be (features are checked by their extractor, the backend name by the registry)
RULES = {
    "bovw.words": int_rule(2),
    "bovw.sqrt_tf": FLAG_RULE,
    "bovw.stop_fraction": number_rule(0, 1),
    "bovw.train_max_descriptors": int_rule(1),
    "vlad.centroids": int_rule(2),
    "vlad.pca_dim": int_rule(1),
    "vlad.factory": (lambda v: isinstance(v, str) and v != "", "a faiss factory string or auto"),
    "vlad.nprobe": (lambda v: v == "auto" or is_int(v, 1), "an integer >= 1 or auto"),
    "vlad.train_max_descriptors": int_rule(1),
    "local.store_descriptors": FLAG_RULE,
    "global.enabled": FLAG_RULE,
    "global.colour": (lambda v: v in ("auto", True, False), "auto, true or false"),
    "tiebreak.enabled": FLAG_RULE,
    "tiebreak.long_side": int_rule(32),
    "tiebreak.max_keypoints": int_rule(8),
    "tiebreak.candidates": int_rule(2),
    "tiebreak.margin_sigma": number_rule(0, 100),
    "tiebreak.min_inliers": int_rule(1),
    "backend": (lambda v: isinstance(v, str), "a backend name"),
    "milvus.uri": _text_or_null("a URI or a file path"),
    "milvus.collection": _text_or_null("a collection name"),
    "milvus.index": (lambda v: v in ("auto", "FLAT", "HNSW"), "auto, FLAT or HNSW"),
    "milvus.hnsw_m": int_rule(2),
    "milvus.ef_construction": int_rule(1),
    "milvus.ef": int_rule(1),
    "milvus.batch": int_rule(1),
    "seed": int_rule(0),
}


def validate(conf: dict) -> dict:
    """conf itself, once every value is one its component accepts (ConfigError naming the key otherwise):
    checked before any work starts, not deep inside a worker process."""
    check_rules(conf, RULES)
    features = conf["features"]
    if not isinstance(features, dict) or "name" not in features:
        raise ConfigError(f"features must be an object with a name, got {features!r}")
    get_extractor(features["name"], {k: v for k, v in features.items() if k != "name"})
    if conf["vlad"]["factory"] != "auto":
        from .ann import make_index

        make_index(conf["vlad"]["factory"], conf["vlad"]["pca_dim"])
    return conf


def resolve(preset: str = "default", overrides: dict | None = None) -> dict:
    """The full, validated configuration of a preset with overrides applied."""
    return validate(merge(merge(DEFAULT, PRESETS.get(preset)), overrides or {}))
