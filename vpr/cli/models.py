"""`vpr models export`: a torch global descriptor (yours, or a public one your own code loads) as an ONNX
file with its model card, for `vpr index --model` (needs the train extra, torch)."""

from __future__ import annotations

from pathlib import Path

from ..errors import VprError
from .args import positive_int, training_module
from .commands import summary


def _size(text: str) -> list[int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise VprError(f"--input-size {text!r}: give WIDTHxHEIGHT, e.g. 320x240") from None
    return [w, h]


def _three(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        raise VprError(f"{text!r}: give three numbers, comma-separated (R,G,B of the [0, 1] pixels)")
    return values


def register(sub) -> None:
    p = sub.add_parser("models", help=summary("models"), description=__doc__)
    what = p.add_subparsers(dest="models_command", required=True)
    e = what.add_parser(
        "export",
        help="export a torch module with its model card, checked against torch",
        description="Export the torch.nn.Module of a Python entry point (package.module:name, a Module class "
        "or a function returning one; its weights loaded by your code) to one ONNX file whose model card "
        "says how to feed it: input size or longer side, colour, mean/std, output dimension, name, source, "
        "licence. The export is run on generated images and refused when it differs from torch by more "
        "than 1e-5. vpr never downloads weights.",
    )
    e.add_argument("entry", help="package.module:name of the torch module (or of a function making it)")
    e.add_argument("--out", required=True, help="output .onnx file")
    shape = e.add_mutually_exclusive_group(required=True)
    shape.add_argument("--input-size", type=_size, help="fixed input WIDTHxHEIGHT (e.g. 320x240)")
    shape.add_argument("--long-side", type=positive_int, help="images resized to this longer side")
    e.add_argument(
        "--multiple", type=positive_int, default=16, help="with --long-side: sides rounded to this"
    )
    e.add_argument(
        "--colour", choices=("rgb", "grey"), default="rgb", help="what the model sees (default rgb)"
    )
    e.add_argument("--mean", type=_three, help="pixel mean, R,G,B of [0, 1] pixels (default ImageNet's)")
    e.add_argument("--std", type=_three, help="pixel std, R,G,B (default ImageNet's)")
    e.add_argument("--name", required=True, help="the model's name (shown in logs and the index manifest)")
    e.add_argument("--source", default="", help="where the weights come from (a URL, a paper)")
    e.add_argument("--licence", default="", help="the weights' licence")
    e.set_defaults(func=export)


def export(args) -> None:
    module = training_module("model_export")
    card = {"name": args.name, "colour": args.colour, "source": args.source, "licence": args.licence}
    card["input"] = (
        {"size": args.input_size}
        if args.input_size
        else {"long_side": args.long_side, "multiple": args.multiple}
    )
    if args.mean:
        card["mean"] = args.mean
    if args.std:
        card["std"] = args.std
    out = module.main(args.entry, Path(args.out), card)
    print(f"wrote {out}")
