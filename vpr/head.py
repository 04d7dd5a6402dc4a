"""What `vpr train` learns on top of the frozen default pyramid (`Head`: a matrix per part, a weight per
cell and per part, a learned whitening) and how a model file carries it (`encode_head`/`decode_head`,
checked on load); `vpr.learned.pool_cells` applies it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError
from .vlad import l2n


@dataclass
class Head:
    """What `vpr train` learned on top of the frozen pyramid: one matrix per part (maps), applied to each
    cell's GeM before its normalisation; a weight per cell of each part ([cells] per part) and per part
    ([parts]), which scale the normalised cells and the part (None: all 1, as before they were learned);
    and optionally a learned whitening of the whole descriptor (`training.whitening`:
    x -> l2n(whiten @ (x - mean)), [D, D] and [D])."""

    maps: list[np.ndarray]
    mean: np.ndarray | None = None
    whiten: np.ndarray | None = None
    cell_weights: list[np.ndarray] | None = None
    part_weights: np.ndarray | None = None


def whiten(x: np.ndarray, mean: np.ndarray, proj: np.ndarray) -> np.ndarray:
    """Whitened unit descriptors, x [D] or [N, D]: l2n(proj (x - mean)) (`training.whitening` fits it)."""
    return l2n((np.asarray(x, np.float32) - mean) @ proj.T)


def pyramid_dim(parts: list[dict]) -> int:
    """The dimension of a pyramid's descriptor: every cell of every part."""
    return sum(pt["grid"][0] * pt["grid"][1] * pt["channels"] for pt in parts)


# ONNX metadata key of a fine-tuned pyramid's head: base64 of an .npz, part0..partN (with learned cell
# weights, cells0..cellsN and part_weights; with a learned whitening, whiten_mean and whiten)
HEAD_KEY = "vpr_head"


def encode_head(head: Head) -> str:
    """The metadata value that stores a head in the model file (read back by decode_head)."""
    import base64
    import io

    arrays = {f"part{i}": np.asarray(w, np.float32) for i, w in enumerate(head.maps)}
    if head.cell_weights is not None:
        arrays.update({f"cells{i}": np.asarray(w, np.float32) for i, w in enumerate(head.cell_weights)})
        arrays["part_weights"] = np.asarray(head.part_weights, np.float32)
    if head.whiten is not None:
        arrays.update(
            whiten_mean=np.asarray(head.mean, np.float32), whiten=np.asarray(head.whiten, np.float32)
        )
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return base64.b64encode(buf.getvalue()).decode()


def decode_head(text: str, parts: list[dict], where: Path) -> Head:
    import base64
    import io

    try:
        with np.load(io.BytesIO(base64.b64decode(text)), allow_pickle=False) as z:
            maps = [z[f"part{i}"].astype(np.float32) for i in range(len(parts))]
            white = [z[k].astype(np.float32) for k in ("whiten_mean", "whiten") if k in z.files]
            weighted = "part_weights" in z.files
            cells = [z[f"cells{i}"].astype(np.float32) for i in range(len(parts))] if weighted else None
            part_weights = z["part_weights"].astype(np.float32) if weighted else None
    except (ValueError, KeyError, OSError) as exc:
        raise ConfigError(f"{where}: unreadable fine-tuned head ({exc})") from None
    for w, pt in zip(maps, parts):
        if w.shape != (pt["channels"], pt["channels"]):
            raise ConfigError(f"{where}: a head matrix of shape {w.shape} for {pt['channels']} channels")
    if not all(np.isfinite(w).all() for w in [*maps, *white]):
        raise ConfigError(f"{where}: the fine-tuned head holds NaN or Inf values; not a usable model")
    if weighted:
        _check_weights(cells, part_weights, parts, where)
    if not white:
        return Head(maps, cell_weights=cells, part_weights=part_weights)
    dim = pyramid_dim(parts)
    if len(white) != 2 or white[0].shape != (dim,) or white[1].shape != (dim, dim):
        shapes = " and ".join(str(w.shape) for w in white)
        raise ConfigError(f"{where}: a whitening of shape {shapes} for a {dim}-d descriptor")
    return Head(maps, white[0], white[1], cells, part_weights)


def _check_weights(cells: list[np.ndarray], part_weights: np.ndarray, parts: list[dict], where: Path) -> None:
    """A head's cell and part weights: one positive, finite weight per cell of each part and per part."""
    shapes = [(pt["grid"][0] * pt["grid"][1],) for pt in parts]
    if [w.shape for w in cells] != shapes or part_weights.shape != (len(parts),):
        got = ", ".join(str(w.shape) for w in [*cells, part_weights])
        raise ConfigError(f"{where}: cell and part weights of shapes {got} for a pyramid of cells {shapes}")
    if not all(np.isfinite(w).all() and (w > 0).all() for w in [*cells, part_weights]):
        raise ConfigError(f"{where}: a cell or part weight that is not a positive number")
