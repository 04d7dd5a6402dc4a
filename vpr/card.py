"""The `vpr` metadata every global-descriptor ONNX model carries (its model card), read and checked
field by field: a user's model (kind `global`, from `vpr models export`: input size or long side,
colour, mean/std, dimension, name), the default pyramid (`feature-maps`) and a NetVLAD export."""

from __future__ import annotations

import json
from pathlib import Path

from .errors import ConfigError, is_int

MAX_SIDE = 4096  # a longer side or input side from metadata beyond this is refused (memory per image)
MAX_GRID = 16
MAX_DIM = 1 << 20


CARD_FIELDS = (
    'input ({"size": [w, h]} or {"long_side": n, "multiple": 16}), colour (rgb or grey), mean, std, dim, name'
)


def _numbers(v, n: int, positive: bool = False) -> bool:
    ok = isinstance(v, list) and len(v) == n
    return ok and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and (x > 0 or not positive) for x in v
    )


def _check_card(meta: dict, bad, outputs: int) -> None:
    """The model card of a user's model (kind `global`, written by `vpr models export`)."""
    inp = meta.get("input")
    if not isinstance(inp, dict) or ("size" in inp) == ("long_side" in inp):
        raise bad("input", 'must be {"size": [w, h]} or {"long_side": n, "multiple": m}')
    size, side = inp.get("size"), inp.get("long_side")
    if size is not None and not (
        isinstance(size, list) and len(size) == 2 and all(is_int(x, 32, MAX_SIDE) for x in size)
    ):
        raise bad("input.size", f"must be [width, height], integers in [32, {MAX_SIDE}], not {size!r}")
    if side is not None and not is_int(side, 32, MAX_SIDE):
        raise bad("input.long_side", f"must be an integer in [32, {MAX_SIDE}], not {side!r}")
    if side is not None and not is_int(inp.get("multiple", 16), 1, 256):
        raise bad("input.multiple", f"must be an integer in [1, 256], not {inp.get('multiple')!r}")
    if meta.get("colour") not in ("rgb", "grey"):
        raise bad("colour", f"must be rgb or grey, not {meta.get('colour')!r}")
    for field, positive in (("mean", False), ("std", True)):
        if not _numbers(meta.get(field), 3, positive):
            raise bad(
                field, f"must be 3 {'positive ' if positive else ''}numbers (of the [0, 1] pixels, RGB order)"
            )
    if not is_int(meta.get("dim"), 1, MAX_DIM):
        raise bad("dim", f"must be a positive integer, not {meta.get('dim')!r}")
    if not isinstance(meta.get("name"), str) or not meta["name"]:
        raise bad("name", "must name the model")
    if outputs < 1:
        raise bad("dim", "the model has no output")


def card_input(card: dict) -> tuple[int, int]:
    """(width, height) a card's model sees for a 4:3 landscape image (its fixed size, or its long side)."""
    inp = card["input"]
    if "size" in inp:
        return tuple(inp["size"])
    m = int(inp.get("multiple", 16))
    w = int(inp["long_side"])
    return w, max(m, round(w * 3 / 4 / m) * m)


def read_meta(path: Path, text: str, outputs: int) -> dict:
    """The `vpr` metadata of a global-descriptor model, checked field by field: anything a model file can
    say wrong (not JSON, a local-feature model, a missing or out-of-range field) is one ConfigError naming
    the file and the field, and every size that decides memory per image is bounded."""

    def bad(field: str, what: str) -> ConfigError:
        return ConfigError(f"{path}: vpr metadata {field} {what}")

    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{path}: vpr metadata is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise ConfigError(f"{path}: vpr metadata must be a JSON object")
    kind = meta.get("kind", "netvlad")
    if kind == "xfeat":
        raise ConfigError(
            f"{path}: an XFeat local-feature model, not a global descriptor (give it to --xfeat)"
        )
    if kind not in ("feature-maps", "netvlad", "global"):
        raise bad("kind", f"{kind!r} is not a global-descriptor kind (global, feature-maps or netvlad)")
    w = meta.get("fusion_weight")
    if w is not None and not (isinstance(w, (int, float)) and not isinstance(w, bool) and 0 <= w <= 1e6):
        raise bad("fusion_weight", f"must be a number from 0 to 1e6, not {w!r}")
    if kind == "global":
        _check_card(meta, bad, outputs)
    elif kind == "feature-maps":
        if not is_int(meta.get("long_side"), 32, MAX_SIDE):
            raise bad("long_side", f"must be an integer in [32, {MAX_SIDE}], not {meta.get('long_side')!r}")
        parts = meta.get("parts")
        if not isinstance(parts, list) or not parts or not all(isinstance(pt, dict) for pt in parts):
            raise bad("parts", "must be a non-empty list of objects")
        if len(parts) != outputs:
            raise bad("parts", f"lists {len(parts)} part(s) but the model has {outputs} output(s)")
        for i, pt in enumerate(parts):
            grid = pt.get("grid")
            if not (isinstance(grid, list) and len(grid) == 2 and all(is_int(g, 1, MAX_GRID) for g in grid)):
                raise bad(
                    f"parts[{i}].grid", f"must be [rows, cols], integers in [1, {MAX_GRID}], not {grid!r}"
                )
            if not is_int(pt.get("channels"), 1, 1 << 14):
                raise bad(f"parts[{i}].channels", f"must be a positive integer, not {pt.get('channels')!r}")
            w = pt.get("weight")
            if not (isinstance(w, (int, float)) and not isinstance(w, bool) and 0 < w < 1e6):
                raise bad(f"parts[{i}].weight", f"must be a positive number, not {w!r}")
    else:
        size = meta.get("input_size")
        if not (isinstance(size, list) and len(size) == 2 and all(is_int(x, 32, MAX_SIDE) for x in size)):
            raise bad("input_size", f"must be [width, height], integers in [32, {MAX_SIDE}], not {size!r}")
        if not is_int(meta.get("dim"), 1, MAX_DIM):
            raise bad("dim", f"must be a positive integer, not {meta.get('dim')!r}")
    return meta
