"""The index configuration (`DEFAULT`, the named `PRESETS`): what shapes an index on disk, its checks and
its upgrade from older manifests. Each component keeps its own `default_conf` beside it (features, verification,
training); the `query` section holds the index's recorded defaults of the query options (`vpr.options`),
which shape no file and enter no cache key."""

from __future__ import annotations

import copy

from . import options, registry
from .errors import FLAG_RULE, ConfigError, check_rules, int_rule, is_int, number_rule
from .features import RootSIFT, get_extractor
from .kinds import model_kinds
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
    # the learned global descriptor (method `learned`): the default network of vpr.models unless
    # `vpr index --model MODEL`; colour "auto" shows the network grey images when the database is grey
    # factory / nprobe: its own faiss index (`auto`: exact below 50,000 images, above them IVF with PQ
    # codes of one 4-bit sub-quantizer per 8 dimensions: at 100k the 1,920-d descriptor's exact top-1
    # came back for 0.97 of the queries, against 0.83 with VLAD's 64 sub-quantizers; README "Scale-out")
    # kinds: the model kinds of vpr.kinds the index computes (`vpr index --kinds learned,lite1`), each
    # with its own folder and search; `fused` fuses them all
    "learned": {"enabled": True, "kinds": ["learned"], "colour": "auto", "factory": "auto", "nprobe": "auto"},
    # XFeat features of every database image for the tie-break (vpr.tiebreak): longer side long_side, at
    # most max_keypoints; the rule's numbers are query options (query.tiebreak). A database of small
    # frames is upsampled at most max_upsample times (its images' median longer side): the side the index
    # records, which its queries are resized to as well
    "xfeat": {"enabled": True, "long_side": 640, "max_upsample": 5.0, "max_keypoints": 1024},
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
    # the query options' defaults this index records (vpr.options); a query may override each
    "query": copy.deepcopy(options.default_conf),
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


# what builds made before these options were recorded in the manifest used (OpenCV's doubled octave)
LEGACY_FEATURES = {"rootsift": {"contrast_threshold": 0.02, "first_octave": -1}}


def upgrade(conf: dict) -> dict:
    """An index manifest's configuration read the way this version reads it: the sections renamed since
    through `canonical`, the one table of renames that a call's overrides go through too (global ->
    learned; tiebreak -> xfeat and query.tiebreak), then the options older versions did not record filled
    in with the values those versions used, so their queries are extracted the way the index was."""
    out = canonical(conf)
    out["features"] = {**LEGACY_FEATURES.get(conf["features"]["name"], {}), **out["features"]}
    # before the learned descriptor was a default, an index had one only when built with --netvlad;
    # before it had its own faiss options, VLAD's built its index too; before vpr.kinds, the one kind
    learned = out.get("learned", {"enabled": False, "colour": False})
    vlad = out["vlad"]
    out["learned"] = {"factory": vlad["factory"], "nprobe": vlad["nprobe"], "kinds": ["learned"], **learned}
    if "xfeat" not in conf:
        # what an old tiebreak section recorded of the extraction, else no XFeat features (before the
        # tie-break); no max_upsample: those versions extracted at long_side whatever the images' size
        recorded = out.get("xfeat", {"enabled": False})
        out["xfeat"] = {k: recorded.get(k, v) for k, v in DEFAULT["xfeat"].items() if k != "max_upsample"}
    if "query" not in conf:  # before the query options were recorded: today's, with an old tie-break's rule
        out["query"] = registry.merge(DEFAULT["query"], out.get("query", {}), "query")
    return out


def canonical(overrides: dict | None) -> dict:
    """Overrides with the names of older versions spelled the new way: `global` is `learned`; `tiebreak`'s
    extraction options are `xfeat`, its rule `query.tiebreak`; the query section's own old names as a
    call's options have them (vpr.options.canonical: `netvlad` fusion weights are `learned`'s)."""
    out = copy.deepcopy(overrides or {})
    if "global" in out:
        out["learned"] = {**out.pop("global"), **out.get("learned", {})}
    old = out.pop("tiebreak", None)
    if isinstance(old, dict):
        extraction = {
            k: v for k, v in old.items() if k not in options.default_conf["tiebreak"] or k == "enabled"
        }
        rule = {k: v for k, v in old.items() if k in options.default_conf["tiebreak"]}
        if extraction:
            out["xfeat"] = {**extraction, **out.get("xfeat", {})}
        if rule:
            query = out.setdefault("query", {})
            query["tiebreak"] = {**rule, **query.get("tiebreak", {})}
    elif old is not None:
        raise ConfigError(f"tiebreak must be an object, got {old!r}")
    if isinstance(out.get("query"), dict):  # the query section: the same translation as a call's options
        out["query"] = options.canonical(out["query"])
    return out


def _model_kinds(v) -> bool:
    return isinstance(v, list) and 0 < len(v) == len(set(v)) and all(k in model_kinds() for k in v)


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
    "learned.enabled": FLAG_RULE,
    "learned.factory": (lambda v: isinstance(v, str) and v != "", "a faiss factory string or auto"),
    "learned.nprobe": (lambda v: v == "auto" or is_int(v, 1), "an integer >= 1 or auto"),
    "learned.kinds": (
        _model_kinds,
        f"a non-empty list of distinct model kinds of {{{','.join(model_kinds())}}}",
    ),
    "learned.colour": (lambda v: v in ("auto", True, False), "auto, true or false"),
    "xfeat.enabled": FLAG_RULE,
    "xfeat.long_side": int_rule(32),
    "xfeat.max_upsample": number_rule(1),
    "xfeat.max_keypoints": int_rule(8),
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
    options.check(conf["query"])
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
    return validate(registry.merge(registry.merge(DEFAULT, PRESETS.get(preset)), canonical(overrides)))
