"""The models an index is built with: which network describes each global kind and in which colour mode
(checked before any work), the weight a trained model asks for in `fused`, and the side XFeat extracts
at. `vpr index`, `vpr loops`, `vpr sfm` and the training cache each choose them here."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .. import kinds
from ..errors import ConfigError, VprError
from ..images import open_header, read_image
from ..log import logger


def refuse_external_data(model: Path) -> None:
    """ConfigError when the model loads only beside the files it was saved with (ONNX external data):
    an index holds the one model file, so such a model would publish an index no query can load."""
    import tempfile

    from ..runtime import onnx_session

    with tempfile.TemporaryDirectory(prefix="vpr-model-") as tmp:
        alone = Path(tmp) / "model.onnx"
        shutil.copyfile(model, alone)
        try:
            onnx_session(alone, 1, "missing")
        except ConfigError:
            raise ConfigError(
                f"{model}: the model keeps its weights in external data files beside it, and an index "
                "holds one model file; save it as one (onnx.save(m, path, save_as_external_data=False))"
            ) from None


def global_models(conf: dict, model: Path | None, images) -> tuple[dict, dict, dict]:
    """({kind: (ONNX model, colour)} of the model kinds conf computes (vpr.kinds; empty with
    learned.enabled false), conf with the colour mode resolved, what the manifest records of each model:
    its name, whether it was trained, and a trained model's provenance). model: the learned kind's ONNX
    file (default: vpr.models' network); every other kind has its registered network."""
    if model is None and not conf["learned"]["enabled"]:
        return {}, conf, {}
    from ..models import kind_model

    wanted = list(conf["learned"]["kinds"])
    if model is not None and "learned" not in wanted:
        wanted.insert(0, "learned")  # --model gives the learned kind
    grey = None  # judged once, on the first colour model
    models, about, colour = {}, {}, conf["learned"]["colour"]
    for kind in kinds.order(wanted):
        path = Path(model) if kind == "learned" and model is not None else kind_model(kind)
        enc = check_model(path)
        c = colour
        if c == "auto":
            grey = grey_database(images) if grey is None and enc.colour else grey
            c = enc.colour and not grey
            if enc.colour and not c:
                logger.info(
                    "the database images are greyscale: the %s descriptor sees grey queries too", kind
                )
        enc.colour = bool(c)
        models[kind] = (path, bool(c))
        logger.info("%s descriptor: %s from %s", kind, enc.describe(), path)
        about[kind] = {"name": enc.meta.get("name", enc.architecture), "kind": enc.architecture}
        about[kind]["trained"] = bool(enc.meta.get("trained"))
        if enc.meta.get("provenance"):
            about[kind]["provenance"] = enc.meta["provenance"]
        conf = trained_fusion_weight(conf, kind, enc.meta)
    # the recorded colour mode: the learned kind's (another kind's when the index has none)
    resolved = models["learned"][1] if "learned" in models else next(iter(models.values()))[1]
    learned = {**conf["learned"], "enabled": True, "kinds": list(models), "colour": resolved}
    return models, {**conf, "learned": learned}, about


def trained_fusion_weight(conf: dict, kind: str, meta: dict) -> dict:
    """conf with the kind's weight in `fused` set to the one its trained model records (`vpr export`:
    how much better than the default it validated), when conf leaves the default weight: an index of a
    trained model fuses by that model's evidence, so the untrained streams do not outvote it."""
    from ..options import default_conf as query_defaults

    w = meta.get("fusion_weight")
    weights = conf["query"]["fusion"]["weights"]
    if w is None or weights.get(kind) != query_defaults["fusion"]["weights"].get(kind):
        return conf
    logger.info("the %s descriptor weighs %g in fused (recorded with its trained model)", kind, w)
    fusion = {**conf["query"]["fusion"], "weights": {**weights, kind: float(w)}}
    return {**conf, "query": {**conf["query"], "fusion": fusion}}


def check_model(path: Path):
    """The LearnedEncoder of an ONNX model, after it loads alone and describes two images (NaN, shape):
    a bad model fails here, before any work."""
    from ..learned import LearnedEncoder

    enc = LearnedEncoder(path)
    refuse_external_data(path)
    refuse_nonfinite_weights(path)
    enc([np.full((96, 128, 3), 128, np.uint8), np.indices((96, 128, 3)).sum(0).astype(np.uint8)])
    return enc


def refuse_nonfinite_weights(path: Path) -> None:
    """ConfigError naming the first weight of an ONNX model that holds NaN or Inf (an activation that
    clips, or a normalisation of a zero vector, can hide it from the model's outputs)."""
    from ..onnx_weights import nonfinite

    try:
        bad = nonfinite(path)
    except ValueError as exc:
        raise ConfigError(f"{path}: not a readable ONNX file ({exc})") from None
    if bad:
        name, count = bad[0]
        more = f" (and {len(bad) - 1} more tensors)" if len(bad) > 1 else ""
        raise ConfigError(
            f"{path}: weight {name!r} holds {count} NaN or Inf value(s){more}; not a usable model"
        )


def xfeat_options(conf: dict, models: dict, images=None) -> dict | None:
    """What the tie-break's XFeat extraction needs ({model, long_side, max_keypoints}), or None: the
    tie-break is off, or there is no learned descriptor whose near-ties it would break. With the database
    images, long_side is at most max_upsample times their median longer side (xfeat_side)."""
    t = conf["xfeat"]
    if not t["enabled"] or "learned" not in models:
        return None
    from ..models import xfeat_model

    side = t["long_side"] if images is None else xfeat_side(images, t["long_side"], t["max_upsample"])
    return {"model": str(xfeat_model()), "long_side": side, "max_keypoints": t["max_keypoints"]}


def xfeat_side(images, long_side: int, max_upsample: float, sample: int = 16) -> int:
    """The longer side XFeat sees the database (and its queries) at: long_side, or max_upsample times the
    median longer side of up to sample images spread over the database when that is smaller. Upsampling
    a 64-px frame to 640 px adds no detail, and costs XFeat (and the matching) ~4x its time at 320 px."""
    sides = []
    for im in spread_sample(images, sample):
        try:
            with open_header(im.path) as header:
                sides.append(max(header.size))
        except (OSError, ValueError):  # unreadable here: the extraction says so, image by image
            continue
    if not sides:
        return long_side
    median = float(np.median(sides))
    side = min(long_side, max(32, round(max_upsample * median)))
    if side < long_side:
        logger.info(
            "XFeat at %d px (database images %d px: at most %gx upsampled, not %d)",
            side,
            int(median),
            max_upsample,
            long_side,
        )
    return side


def spread_sample(images: list, sample: int) -> list:
    """Up to sample images spread evenly over the database (what is judged of it from a few)."""
    return images[:: max(1, len(images) // sample)][:sample]


def grey_database(images, sample: int = 16) -> bool:
    """Whether the database is greyscale, judged on up to sample images spread over it."""
    from ..learned import is_grey

    seen = []
    for im in spread_sample(images, sample):
        try:
            seen.append(is_grey(read_image(im.path)))
        except VprError:
            continue
    return bool(seen) and all(seen)
