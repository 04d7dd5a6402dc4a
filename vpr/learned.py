"""Learned global descriptors with onnxruntime (no torch).

Two kinds of exported model, told apart by their `vpr` metadata:
- `feature-maps` (the default of every index): ImageNet EfficientNet-Lite0 cut at several stages; the
  maps are pooled here by a spatial GeM pyramid (`gem_pyramid`), so no fitting to the database is needed.
- a NetVLAD export (`vpr export`, trained or k-means-initialised): pooling and whitening inside the model,
  a fixed input size.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .card import CARD_FIELDS, read_meta
from .errors import ConfigError
from .head import HEAD_KEY, Head, decode_head, pyramid_dim, whiten
from .runtime import onnx_session
from .vlad import l2n  # the one L2 normalisation (zero vectors stay zero)

MEAN = np.array((0.485, 0.456, 0.406), np.float32)[:, None, None]
STD = np.array((0.229, 0.224, 0.225), np.float32)[:, None, None]
GEM_P = 3.0


def to_rgb(img: np.ndarray, colour: bool) -> np.ndarray:
    """[H, W, 3] uint8 RGB from a BGR or grayscale image; colour False gives the grey image x3."""
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if not colour:
        return np.repeat(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)[:, :, None], 3, axis=2)
    return img[:, :, ::-1]


def normalise(rgb: np.ndarray) -> np.ndarray:
    """[3, H, W] float32 network input: /255 and ImageNet mean/std."""
    return (rgb.astype(np.float32).transpose(2, 0, 1) / 255.0 - MEAN) / STD


def preprocess(img: np.ndarray, size: tuple[int, int], colour: bool = False) -> np.ndarray:
    """[3, H, W] input resized to size (width, height): the NetVLAD exports' fixed-size convention.
    Training and export use this same function."""
    return normalise(cv2.resize(to_rgb(img, colour), tuple(size), interpolation=cv2.INTER_AREA))


MIN_SIDE = 64  # the network's deeper blocks need maps of >= 2 px at stride 32 (a 16-px side failed)


def resize_long_side(img: np.ndarray, long_side: int, stride: int = 16) -> np.ndarray:
    """img resized (up or down) so its longer side is long_side, both sides multiples of stride; the
    shorter side is stretched to at least MIN_SIDE (a 1 x 20000 sliver is still described, not a 500)."""
    h, w = img.shape[:2]
    s = long_side / max(h, w)
    least = max(stride, MIN_SIDE)
    size = (max(least, round(w * s / stride) * stride), max(least, round(h * s / stride) * stride))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)


def gem_cells(fmap: np.ndarray, rows: int, cols: int, p: float = GEM_P) -> np.ndarray:
    """[rows * cols, C] GeM of each cell of a rows x cols grid over fmap [C, h, w] (not normalised), cells
    in row-major order. Cells split the map as evenly as integers allow; a map smaller than the grid
    reuses its edge cells."""
    c, h, w = fmap.shape
    x = np.clip(fmap, 1e-6, None) ** p
    out = []
    for a in range(rows):
        r0 = min(a * h // rows, h - 1)
        r1 = max((a + 1) * h // rows, r0 + 1)
        for b in range(cols):
            c0 = min(b * w // cols, w - 1)
            c1 = max((b + 1) * w // cols, c0 + 1)
            out.append(x[:, r0:r1, c0:c1].reshape(c, -1).mean(1) ** (1.0 / p))
    return np.stack(out)


def gem_grid(fmap: np.ndarray, rows: int, cols: int, p: float = GEM_P) -> np.ndarray:
    """[rows * cols * C] GeM of each cell of a rows x cols grid over fmap, each cell L2-normalised."""
    return l2n(gem_cells(fmap, rows, cols, p)).reshape(-1)


def pool_cells(cells: list[np.ndarray], parts: list[dict], head: Head | None = None) -> np.ndarray:
    """[D] unit descriptor from each part's raw cell GeMs [cells, C]: a cell is mapped by its part's
    learned matrix (head, from `vpr train`; none for the untrained default) and L2-normalised (and scaled
    by its learned weight), a part's cells are unit-normalised together and scaled by sqrt(weight) (times
    its learned weight), so the cosine of two descriptors is the weighted mean of the parts' cosines; then
    the head's whitening, if it has one. `training.pyramid.PyramidHead` is the same in torch (before the
    whitening)."""
    pieces = []
    for i, (x, pt) in enumerate(zip(cells, parts)):
        y = l2n(x if head is None else x @ head.maps[i].T)
        scale = np.sqrt(pt["weight"])
        if head is not None and head.cell_weights is not None:
            y = y * head.cell_weights[i][:, None]
            scale = scale * float(head.part_weights[i])
        pieces.append(scale * l2n(y.reshape(-1)))
    d = l2n(np.concatenate(pieces))
    if head is not None and head.whiten is not None:
        d = whiten(d, head.mean, head.whiten)
    return d.astype(np.float32)


def gem_pyramid(fmaps: list[np.ndarray], parts: list[dict], head: Head | None = None) -> np.ndarray:
    """[D] unit descriptor: the parts' grid GeMs pooled by pool_cells."""
    return pool_cells([gem_cells(f, *pt["grid"]) for f, pt in zip(fmaps, parts)], parts, head)


class LearnedEncoder:
    """Images (BGR [H, W, 3] or grayscale [H, W] uint8) -> L2-normalised global descriptors [N, dim]."""

    def __init__(self, model_path: str | Path, threads: int | None = None, colour: bool | None = None):
        path = Path(model_path)
        self.session = onnx_session(path, threads, "no such model (export one with `vpr export`)")
        meta = self.session.get_modelmeta().custom_metadata_map
        if "vpr" not in meta:
            raise ConfigError(
                f"{path}: the model carries no model card (the ONNX metadata key 'vpr'), so vpr cannot tell "
                f"how to feed it; make one with `vpr models export`, or add a card of kind global: {CARD_FIELDS}"
            )
        self.meta = read_meta(path, meta["vpr"], len(self.session.get_outputs()))
        self.architecture = self.meta.get("kind", "netvlad")
        # NetVLAD exports were trained on the grey image; the pyramid sees colour unless told otherwise
        default = self.architecture == "feature-maps"
        self.colour = bool(self.meta.get("colour", default)) if colour is None else colour
        self.head: Head | None = None  # what `vpr train` learned for a fine-tuned pyramid
        if self.architecture == "global":  # a user's model, fed as its card says
            self.colour = (self.meta["colour"] == "rgb") if colour is None else colour
            self.dim = int(self.meta["dim"])
            self._mean = np.array(self.meta["mean"], np.float32)[:, None, None]
            self._std = np.array(self.meta["std"], np.float32)[:, None, None]
            self._input = self.session.get_inputs()[0].name
        elif self.architecture == "feature-maps":
            self.parts = self.meta["parts"]
            self.long_side = int(self.meta["long_side"])
            self.dim = pyramid_dim(self.parts)
            if HEAD_KEY in meta:
                self.head = decode_head(meta[HEAD_KEY], self.parts, path)
        else:
            self.size = tuple(self.meta["input_size"])  # (width, height)
            self.dim = int(self.meta["dim"])
        self.path = path

    def preprocess(self, img: np.ndarray) -> np.ndarray:
        """[3, H, W] float32 input of a card's model for one image: resized as the card says, colour or
        grey x3, (pixels / 255 - mean) / std."""
        inp = self.meta["input"]
        rgb = to_rgb(img, self.colour)
        if "size" in inp:
            rgb = cv2.resize(rgb, tuple(inp["size"]), interpolation=cv2.INTER_AREA)
        else:
            rgb = resize_long_side(rgb, int(inp["long_side"]), int(inp.get("multiple", 16)))
        return (rgb.astype(np.float32).transpose(2, 0, 1) / 255.0 - self._mean) / self._std

    def describe(self) -> str:
        if self.architecture == "global":
            inp = self.meta["input"]
            shape = (
                f"input {inp['size'][0]}x{inp['size'][1]}"
                if "size" in inp
                else f"longer side {inp['long_side']} px"
            )
            source = f", from {self.meta['source']}" if self.meta.get("source") else ""
            return (
                f"{self.meta['name']} ({self.dim}-d, {shape}, {'colour' if self.colour else 'grey'}{source})"
            )
        if self.architecture == "feature-maps":
            grids = ", ".join(f"block {pt['block']} {pt['grid'][0]}x{pt['grid'][1]}" for pt in self.parts)
            tuned = ", fine-tuned by `vpr train`" if self.head is not None else ""
            if self.head is not None and self.head.whiten is not None:
                tuned += " and whitened"
            return (
                f"{self.meta.get('backbone', 'a')} GeM pyramid{tuned} ({grids}; {self.dim}-d, longer side "
                f"{self.long_side} px, {'colour' if self.colour else 'grey'})"
            )
        return f"NetVLAD ({self.dim}-d, input {self.size[0]}x{self.size[1]})"

    def __call__(self, images: list[np.ndarray], batch: int = 8) -> np.ndarray:
        if not images:
            return np.zeros((0, self.dim), np.float32)
        if self.architecture == "feature-maps":  # sizes differ with the aspect ratio: one image per run
            out = np.stack([self._pyramid(img) for img in images])
        elif self.architecture == "global":
            step = batch if "size" in self.meta["input"] else 1  # a long side: sizes differ per image
            runs = []
            for i in range(0, len(images), step):
                x = np.stack([self.preprocess(g) for g in images[i : i + step]])
                runs.append(self._run({self._input: x})[0])
            out = l2n(np.concatenate(runs).astype(np.float32))
        else:
            runs = []
            for i in range(0, len(images), batch):
                x = np.stack([preprocess(g, self.size, self.colour) for g in images[i : i + batch]])
                runs.append(self._run({"image": x})[0])
            out = np.concatenate(runs)
        if out.ndim != 2 or out.shape[1] != self.dim:
            raise ConfigError(
                f"{self.path}: the model gives descriptors of shape {out.shape[1:]}, not ({self.dim},)"
            )
        if not np.isfinite(out).all():
            raise ConfigError(f"{self.path}: the model gives descriptors that are not finite (NaN or Inf)")
        return out

    def _run(self, feeds: dict) -> list[np.ndarray]:
        """The model's outputs, refused when not finite (checked before any normalisation, which would
        turn a NaN map into a zero descriptor)."""
        outs = self.session.run(None, feeds)
        if not all(np.isfinite(o).all() for o in outs):
            raise ConfigError(f"{self.path}: the model gives descriptors that are not finite (NaN or Inf)")
        return outs

    def cells(self, img: np.ndarray) -> list[np.ndarray]:
        """A feature-maps model's raw cell GeMs of one image, per part [cells, C] (what training reads)."""
        x = normalise(resize_long_side(to_rgb(img, self.colour), self.long_side))[None]
        fmaps = [f[0] for f in self._run({"image": x})]
        return [gem_cells(f, *pt["grid"]) for f, pt in zip(fmaps, self.parts)]

    def _pyramid(self, img: np.ndarray) -> np.ndarray:
        return pool_cells(self.cells(img), self.parts, self.head)


def is_grey(img: np.ndarray, tol: float = 2.0) -> bool:
    """Whether a decoded image carries no colour (a greyscale file, or three equal channels)."""
    if img.ndim == 2:
        return True
    small = cv2.resize(img, (64, 64), interpolation=cv2.INTER_AREA).astype(np.int16)
    return float(np.abs(small - small[:, :, :1]).mean()) <= tol
