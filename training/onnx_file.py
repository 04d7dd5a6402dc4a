"""Writing a torch module as one self-contained ONNX file with vpr's metadata (the key `vpr`), atomically."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch


def write_onnx(
    model: torch.nn.Module, example: torch.Tensor, out: Path, meta: dict, outputs: list[str], dynamic: dict
) -> Path:
    """model traced on example, inputs named `image`, outputs named outputs, dynamic axes dynamic."""
    import onnx

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.onnx's tracer warnings say nothing a user can act on
        torch.onnx.export(
            model,
            (example,),
            str(tmp),
            input_names=["image"],
            output_names=outputs,
            dynamic_axes=dynamic,
            opset_version=17,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    proto.metadata_props.append(onnx.StringStringEntryProto(key="vpr", value=json.dumps(meta)))
    onnx.save_model(proto, str(tmp), save_as_external_data=False)
    os.replace(tmp, out)
    return out
