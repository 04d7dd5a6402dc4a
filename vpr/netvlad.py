"""NetVLAD inference with onnxruntime (no torch): the exported model records its input size."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError

MEAN = np.array((0.485, 0.456, 0.406), np.float32)[:, None, None]
STD = np.array((0.229, 0.224, 0.225), np.float32)[:, None, None]


def preprocess(gray: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[3, H, W] float32 network input from a grayscale uint8 image: resized to size (width, height),
    replicated to 3 channels (the query path decodes grayscale) and ImageNet-normalised.
    Training and export use this same function."""
    img = cv2.resize(gray, tuple(size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    return (np.repeat(img[None], 3, axis=0) - MEAN) / STD


class NetVLADEncoder:
    """Grayscale uint8 images -> L2-normalised (whitened) NetVLAD descriptors [N, dim]."""

    def __init__(self, model_path: str | Path, threads: int | None = None):
        import onnxruntime as ort

        path = Path(model_path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such NetVLAD model (export one with `vpr export`)")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types for bad files
            raise ConfigError(f"{path}: not a loadable ONNX model ({exc})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if "vpr" not in meta:
            raise ConfigError(f"{path}: not a vpr NetVLAD export (no 'vpr' metadata)")
        self.meta = json.loads(meta["vpr"])
        self.size = tuple(self.meta["input_size"])  # (width, height)
        self.dim = int(self.meta["dim"])
        self.path = path

    def __call__(self, grays: list[np.ndarray], batch: int = 8) -> np.ndarray:
        out = []
        for i in range(0, len(grays), batch):
            x = np.stack([preprocess(g, self.size) for g in grays[i : i + batch]])
            out.append(self.session.run(None, {"image": x})[0])
        return np.concatenate(out) if out else np.zeros((0, self.dim), np.float32)
