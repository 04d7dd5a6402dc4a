"""The default global descriptor's network: ImageNet EfficientNet-Lite0 cut at several stages, exported to
ONNX once (from the offline weights wheel) with the feature maps as outputs; `vpr.netvlad` pools them."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch
from torch import nn

from vpr.log import logger

from .model import load_backbone

# block (0-based MBConv index) -> channels, for EfficientNet-Lite0's stages at stride 16 and 32
CHANNELS = {10: 112, 14: 192, 15: 320}


class FeatureMaps(nn.Module):
    """[1, 3, H, W] normalised RGB -> the maps after each block in blocks ([1, C, H/s, W/s] each)."""

    def __init__(self, net: nn.Module, blocks: list[int]):
        super().__init__()
        self.stem = nn.Sequential(net._conv_stem, net._bn0, net._swish)
        self.blocks = nn.ModuleList(net._blocks[: max(blocks) + 1])
        self.taps = sorted(blocks)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.stem(x)
        out = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in self.taps:
                out.append(x)
        return tuple(out)


@torch.no_grad()
def export(out: Path, meta: dict) -> Path:
    """Write the ONNX model of meta's parts (blocks) to out, atomically; meta goes into its metadata."""
    import onnx

    model = FeatureMaps(load_backbone(pretrained=True), [pt["block"] for pt in meta["parts"]]).eval()
    names = [f"block{pt['block']}" for pt in meta["parts"]]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.onnx's tracer warnings say nothing a user can act on
        torch.onnx.export(
            model,
            (torch.zeros(1, 3, 224, 320),),
            str(tmp),
            input_names=["image"],
            output_names=names,
            dynamic_axes={"image": {2: "height", 3: "width"}, **{n: {2: "h", 3: "w"} for n in names}},
            opset_version=17,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    proto.metadata_props.append(onnx.StringStringEntryProto(key="vpr", value=json.dumps(meta)))
    onnx.save_model(proto, str(tmp), save_as_external_data=False)
    os.replace(tmp, out)
    logger.info("exported the %s feature maps (%s) to %s", meta["backbone"], ", ".join(names), out)
    return out
