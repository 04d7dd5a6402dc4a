"""Global descriptor kinds, each one registry entry: how it is computed, where a version stores it, how
much it weighs in `fused`. Everything that handles global descriptors (extraction, the record, writing,
loading, the backends, additions, compaction, fusion, evaluation, `vpr images export`) iterates over an
index's kinds; nothing else names one.

Two sources: `local` (VLAD: from the local features with the index's codebooks, vpr.index.encode) and
`model` (an ONNX model run on the image, vpr.learned). A model kind either names the network vpr exports
itself from an offline weights wheel (`network`, a feature-maps card: vpr.models) or takes the model the
user gives (`learned`: `vpr index --model X.onnx`, any card). Adding a kind is a module with its entry
(see `lite1.py`) and its line in KINDS below."""

from __future__ import annotations

from dataclasses import dataclass

from ..registry import Registry


@dataclass(frozen=True)
class GlobalKind:
    name: str  # the kind's name: a method of `vpr query`, a fusion stream, a key of every per-kind map
    stored: str  # its folder in a version (vNNNN/STORED/vectors.npy) and its Milvus field
    source: str  # "local" (VLAD, from the local features) or "model" (an ONNX model on the image)
    weight: float  # its default weight in `fused` (query option fusion.weights.NAME)
    summary: str  # one line for --help and the logs
    network: dict | None = (
        None  # the feature-maps card vpr exports itself (vpr.models); None: VLAD, the user's
    )


def gem_pyramid(name: str, net: str, stages: tuple[tuple[int, int], ...]) -> dict:
    """The feature-maps card of the default pooling over an ImageNet EfficientNet-Lite (net, e.g.
    "efficientnet-lite1"): stages, (block, channels) of its stride-16 end and the stride-32 blocks
    before and after the last widening, pooled 2x2, 2x3 and 1x1 at half weight (vpr.models.DEFAULT_MODEL's
    pyramid), at a longer side of 320 px."""
    grids = ([2, 2], [2, 3], [1, 1])
    weights = (1.0, 1.0, 0.5)
    return {
        "kind": "feature-maps",
        "name": name,
        "backbone": f"{net} (ImageNet)",
        "net": net,
        "long_side": 320,
        "parts": [
            {"block": b, "channels": c, "grid": g, "weight": w}
            for (b, c), g, w in zip(stages, grids, weights)
        ],
    }


VLAD = GlobalKind("vlad", "vlad", "local", 0.1, "VLAD of the local features (PCA-whitened)")
# its folder and Milvus field keep the name the format's first versions gave them ("netvlad"), so indexes
# of every version read the same way; `network` None: vpr.models.DEFAULT_MODEL unless --model gives one
LEARNED = GlobalKind(
    "learned", "netvlad", "model", 1.0, "the default EfficientNet-Lite0 pyramid, or --model's"
)

KINDS: Registry[GlobalKind] = Registry(
    "descriptor kind",
    {"vlad": VLAD, "learned": LEARNED, "lite1": "vpr.kinds.lite1:KIND", "lite2": "vpr.kinds.lite2:KIND"},
    aliases={"netvlad": "learned"},
)


def get(name: str) -> GlobalKind:
    """The kind registered under name (or an alias); ConfigError listing the valid ones."""
    return KINDS.get(name)


def model_kinds() -> tuple[str, ...]:
    """Every registered kind computed by a model, in registration order (learned first)."""
    return tuple(n for n, k in KINDS.items() if k.source == "model")


def stored(kind: str) -> str:
    """The on-disk (folder, Milvus field) name of a registered kind."""
    return KINDS.get(kind).stored


def order(kinds) -> tuple[str, ...]:
    """kinds in registration order (vlad, learned, then the others): the order every per-kind map keeps."""
    kinds = set(kinds)
    return tuple(n for n in KINDS if n in kinds)
