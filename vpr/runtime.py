"""onnxruntime sessions of the models vpr runs (the learned descriptor, XFeat): CPU, threads as asked,
a one-line error for a missing or broken file. Serving needs only this, never torch."""

from __future__ import annotations

from pathlib import Path

from .errors import ConfigError


def onnx_session(path: Path, threads: int | None, missing: str):
    """An onnxruntime CPU session of the model at path (threads intra-op threads when given); ConfigError
    `path: missing` when there is no file, naming the problem when it is not a loadable model."""
    import onnxruntime as ort

    if not path.is_file():
        raise ConfigError(f"{path}: {missing}")
    opts = ort.SessionOptions()
    # no busy-waiting between runs: a spinning pool takes the cores that matching and RANSAC need next
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types for bad files
        raise ConfigError(f"{path}: not a loadable ONNX model ({exc})") from None
