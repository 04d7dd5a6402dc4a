"""`vpr models export`: any torch global descriptor as an ONNX file with its model card, checked against
torch on the same images.

The card (the ONNX metadata key `vpr`, kind `global`) says everything an index needs to run the model
the way it was trained: its input (a fixed `size` [w, h], or a `long_side` and the `multiple` both sides
are rounded to), `colour` (rgb or grey), the `mean` and `std` of the [0, 1] pixels, the output `dim`,
and its `name`, `source` and `licence`. The module comes from a Python entry point `package.module:name`
(a `torch.nn.Module` subclass or a function returning a module, called without arguments): a public
descriptor (CosPlace, EigenPlaces, MegaLoc, ...) is one line of a user's own module that loads its
weights; vpr itself never downloads anything.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np
import torch

from vpr.card import card_input, read_meta
from vpr.errors import ConfigError
from vpr.learned import LearnedEncoder
from vpr.log import logger

from .onnx_file import write_onnx

IMAGENET = {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}
TOLERANCE = 1e-5  # largest difference of the unit descriptors, ONNX against torch


def load_entry(entry: str) -> torch.nn.Module:
    """The module named by `package.module:name` (a Module class or a function returning one)."""
    module_name, _, attr = entry.partition(":")
    if not module_name or not attr:
        raise ConfigError(
            f"{entry!r}: give the model as package.module:name (a torch.nn.Module or a factory)"
        )
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{entry}: cannot load it ({exc})") from None
    model = obj() if callable(obj) and not isinstance(obj, torch.nn.Module) else obj
    if not isinstance(model, torch.nn.Module):
        raise ConfigError(f"{entry}: gives a {type(model).__name__}, not a torch.nn.Module")
    return model.eval()


def _probe_images(n: int, size: tuple[int, int]) -> list[np.ndarray]:
    """n BGR uint8 images (w, h): noise, gradients and blocks, the same on every run."""
    rng = np.random.default_rng(0)
    w, h = size
    out = []
    for i in range(n):
        if i % 3 == 0:
            img = rng.integers(0, 256, (h, w, 3))
        elif i % 3 == 1:
            img = (np.indices((h, w, 3)).sum(0) * (i + 1)) % 256
        else:
            img = np.kron(rng.integers(0, 256, (4, 4, 3)), np.ones((h // 4 + 1, w // 4 + 1, 1)))[:h, :w]
        out.append(img.astype(np.uint8))
    return out


def main(entry: str, out: Path, card: dict, check_images: int = 6) -> Path:
    """Export the module of entry with card (size or long_side, colour, mean, std, name, source,
    licence; dim is measured) to out; refused (ConfigError) when its ONNX outputs differ from torch's by
    more than TOLERANCE on check_images generated images."""
    model = load_entry(entry)
    card = {"kind": "global", **IMAGENET, "colour": "rgb", **card}
    probe = card_input(card)
    example = torch.zeros((1, 3, probe[1], probe[0]))
    with torch.no_grad():
        y = model(example)
    if not isinstance(y, torch.Tensor) or y.ndim != 2 or y.shape[0] != 1:
        raise ConfigError(
            f"{entry}: the module must return one [batch, dim] tensor, got {getattr(y, 'shape', y)}"
        )
    card["dim"] = int(y.shape[1])
    read_meta(out, json.dumps(card), 1)  # the card is one an index accepts
    dynamic = {"image": {0: "batch"}, "descriptor": {0: "batch"}}
    if "long_side" in card:
        dynamic["image"] |= {2: "height", 3: "width"}
    write_onnx(model, example, out, card, ["descriptor"], dynamic)
    enc = LearnedEncoder(out)
    images = _probe_images(check_images, (probe[0] + 40, probe[1] + 24))
    ours = enc(images)
    with torch.no_grad():
        theirs = [model(torch.from_numpy(enc.preprocess(img))[None])[0].numpy() for img in images]
    theirs = np.stack([t / max(np.linalg.norm(t), 1e-12) for t in theirs])
    worst = float(np.abs(ours - theirs).max())
    if worst > TOLERANCE:
        out.unlink(missing_ok=True)
        raise ConfigError(
            f"{entry}: the ONNX export differs from torch by {worst:.2e} (> {TOLERANCE:g}); not written"
        )
    logger.info(
        "exported %s (%d-d) to %s; equal to torch within %.1e on %d images",
        entry,
        card["dim"],
        out,
        worst,
        len(images),
    )
    return out
