"""The training options: defaults and checks, without torch (the CLI's help reads them)."""

from __future__ import annotations

from vpr.errors import ConfigError, check_rules, int_rule, is_int, number_rule
from vpr.registry import merge_conf

HEADS = ("pyramid", "netvlad")

default_conf = {
    "head": "pyramid",  # what is trained: pyramid (the default descriptor, fine-tuned) or netvlad
    "input_size": [320, 240],
    "clusters": 64,
    "epochs": 6,
    "lr": 1e-4,
    "margin": 0.1,
    "pos_radius_m": 10.0,
    "neg_radius_m": 25.0,
    "pos_places": 1,
    "neg_places": 10,
    "num_candidates": 1000,
    "num_hard": 10,
    "cache_refresh": 200,
    "queries_per_step": 4,
    "val_fraction": 0.2,
    "patience": 3,
    "pca_dim": 256,
    "train_blocks": 2,
    "cache_frozen": True,
    "device": "auto",
    "seed": 0,
}

# what differs between the heads (user options and a resumed run's own settings override these):
# the pyramid head is a linear map per part over cached cell GeMs, so it takes larger steps and batches
HEAD_DEFAULTS = {
    "pyramid": {"lr": 1e-3, "queries_per_step": 32, "epochs": 12, "patience": 4},
    "netvlad": {},
}


def with_defaults(conf: dict) -> dict:
    """conf over the defaults of its head (the default head when it names none)."""
    head = conf.get("head", default_conf["head"])
    return {**default_conf, **HEAD_DEFAULTS.get(head, {}), **conf}


RULES = {
    "head": (lambda v: v in HEADS, " or ".join(HEADS)),
    "input_size": (
        lambda v: isinstance(v, list) and len(v) == 2 and all(is_int(x, 32) for x in v),
        "[width, height], integers >= 32",
    ),
    "clusters": int_rule(2),
    "epochs": int_rule(1),
    "lr": number_rule(0, open_lo=True),
    "margin": number_rule(0),
    "pos_radius_m": number_rule(0, open_lo=True),
    "neg_radius_m": number_rule(0, open_lo=True),
    "pos_places": int_rule(0),
    "neg_places": int_rule(1),
    "num_candidates": int_rule(1),
    "num_hard": int_rule(1),
    "cache_refresh": int_rule(1),
    "queries_per_step": int_rule(1),
    "val_fraction": number_rule(0, 1),
    "patience": int_rule(1),
    "pca_dim": int_rule(1),
    "train_blocks": int_rule(0),
    "cache_frozen": (lambda v: isinstance(v, bool), "true or false"),
    "device": (lambda v: isinstance(v, str) and v != "", "auto, cpu or a torch device name"),
    "seed": int_rule(0),
}


def validate(conf: dict) -> dict:
    """conf, once every training option is usable (ConfigError naming the option otherwise)."""
    full = vars(merge_conf(default_conf, conf, "training"))
    check_rules(full, RULES)
    if full["neg_radius_m"] <= full["pos_radius_m"]:
        raise ConfigError(
            "neg_radius_m must be larger than pos_radius_m (negatives lie beyond the positives)"
        )
    if full["neg_places"] <= full["pos_places"]:
        raise ConfigError("neg_places must be larger than pos_places (negatives lie beyond the positives)")
    return conf
