"""A model a user brings (`vpr index --model`): every damaged metadata field, a model that gives NaN, a model
that keeps its weights in external data files, each refused in one line naming the file and the field."""

import json

import numpy as np
import pytest

from vpr.cli import main as cli
from vpr.errors import ConfigError
from vpr.learned import LearnedEncoder

onnx = pytest.importorskip("onnx", reason="the onnx package (train extra) writes the test models")
from onnx import TensorProto, helper, numpy_helper

GOOD = {
    "kind": "feature-maps",
    "long_side": 64,
    "parts": [{"block": 0, "channels": 3, "grid": [1, 1], "weight": 1}],
}


def model_file(path, meta, scale: float = 1.0, outputs: int = 1, external: bool = False):
    """An ONNX model: image [1, 3, H, W] -> `outputs` maps, each image x scale (scale NaN: NaN maps);
    `vpr` metadata meta (a dict is written as JSON, a str as it is)."""
    weights = [numpy_helper.from_array(np.full((1, 3, 1, 1), scale, np.float32), "w")]
    names = [f"map{i}" for i in range(outputs)]
    nodes = [helper.make_node("Mul", ["image", "w"], [n]) for n in names]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, None, None])],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in names],
        weights,
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    value = meta if isinstance(meta, str) else json.dumps(meta)
    m.metadata_props.append(onnx.StringStringEntryProto(key="vpr", value=value))
    onnx.save(m, str(path), save_as_external_data=external, location="w.bin", size_threshold=0)
    return path


def test_a_well_formed_model_is_read(tmp_path):
    enc = LearnedEncoder(model_file(tmp_path / "m.onnx", GOOD))
    out = enc([np.full((48, 64, 3), 100, np.uint8)])
    assert out.shape == (1, 3) and np.isfinite(out).all() and enc.dim == 3


@pytest.mark.parametrize(
    "meta, outputs, message",
    [
        ("{not json", 1, "vpr metadata is not JSON"),
        ("[1, 2]", 1, "vpr metadata must be a JSON object"),
        (
            {"kind": "xfeat", "name": "xfeat-sparse-v2"},
            1,
            "an XFeat local-feature model, not a global descriptor",
        ),
        ({"kind": "vit"}, 1, "vpr metadata kind 'vit' is not a global-descriptor kind"),
        ({k: v for k, v in GOOD.items() if k != "parts"}, 1, "vpr metadata parts must be a non-empty list"),
        (
            {**GOOD, "parts": [{**GOOD["parts"][0], "grid": [0, 0]}]},
            1,
            r"parts\[0\].grid must be \[rows, cols\]",
        ),
        ({**GOOD, "parts": [{**GOOD["parts"][0], "channels": "3"}]}, 1, r"parts\[0\].channels must be"),
        ({**GOOD, "parts": [{**GOOD["parts"][0], "weight": -1}]}, 1, r"parts\[0\].weight must be a positive"),
        ({**GOOD, "long_side": 30000}, 1, r"long_side must be an integer in \[32, 4096\], not 30000"),
        (GOOD, 2, "lists 1 part\\(s\\) but the model has 2 output\\(s\\)"),
        ({"kind": "netvlad", "input_size": [60000, 60000], "dim": 3}, 1, "input_size must be"),
        ({"kind": "netvlad", "input_size": [64, 64]}, 1, "vpr metadata dim must be a positive integer"),
    ],
)
def test_damaged_metadata_is_one_line_naming_the_file_and_the_field(tmp_path, meta, outputs, message):
    path = model_file(tmp_path / "m.onnx", meta, outputs=outputs)
    with pytest.raises(ConfigError, match=message) as err:
        LearnedEncoder(path)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


def test_a_model_that_gives_nan_is_refused_before_an_index_is_built(city, tmp_path, capsys):
    path = model_file(tmp_path / "nan.onnx", GOOD, scale=float("nan"))
    out = tmp_path / "idx"
    assert cli(["index", str(city), "--out", str(out), "--model", str(path), "--no-xfeat"]) != 0
    err = capsys.readouterr().err.strip()
    assert "holds 3 NaN or Inf value(s)" in err and "Traceback" not in err  # its weights say so first
    assert not (out / "manifest.json").exists() and not list(out.glob("v*"))


def test_a_model_with_external_data_is_refused_not_published(city, tmp_path, capsys):
    path = model_file(tmp_path / "ext.onnx", GOOD, external=True)
    assert (tmp_path / "w.bin").is_file()
    LearnedEncoder(path)  # it loads beside its data file ...
    out = tmp_path / "idx"
    assert cli(["index", str(city), "--out", str(out), "--model", str(path), "--no-xfeat"]) != 0
    err = capsys.readouterr().err.strip()  # ... but an index holds one model file
    assert "keeps its weights in external data files" in err and "Traceback" not in err
    assert not list(out.glob("v*"))


def _clipped_model(path, w: np.ndarray):
    """image * w, then Clip(0, 6) as ReLU6 does: an Inf weight gives 6, finite outputs that hide it."""
    lo, hi = (numpy_helper.from_array(np.array(v, np.float32), n) for v, n in ((0.0, "lo"), (6.0, "hi")))
    nodes = [
        helper.make_node("Mul", ["image", "w"], ["m"]),
        helper.make_node("Clip", ["m", "lo", "hi"], ["map0"]),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, None, None])],
        [helper.make_tensor_value_info("map0", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(w, "w"), lo, hi],
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    m.metadata_props.append(onnx.StringStringEntryProto(key="vpr", value=json.dumps(GOOD)))
    onnx.save(m, str(path))
    return path


def test_a_weight_that_is_not_finite_is_refused_though_the_outputs_hide_it(city, tmp_path, capsys):
    """Issue 54 item 7: one Inf in a conv weight was accepted and published (a clipping activation turns
    it into a finite output); the weights themselves are checked."""
    from vpr.index.models import check_model

    w = np.ones((1, 3, 1, 1), np.float32)
    w[0, 1] = np.inf
    path = _clipped_model(tmp_path / "inf.onnx", w)
    enc = LearnedEncoder(path)
    assert np.isfinite(enc([np.full((64, 64, 3), 128, np.uint8)])).all()  # the outputs say nothing
    with pytest.raises(ConfigError, match=r"weight 'w' holds 1 NaN or Inf value\(s\); not a usable model"):
        check_model(path)
    out = tmp_path / "idx"
    assert cli(["index", str(city), "--out", str(out), "--model", str(path), "--no-xfeat"]) != 0
    err = capsys.readouterr().err.strip()
    assert "weight 'w' holds 1 NaN or Inf" in err and "Traceback" not in err and not list(out.glob("v*"))
    check_model(_clipped_model(tmp_path / "ok.onnx", np.ones((1, 3, 1, 1), np.float32)))  # finite: used


def test_a_fine_tuned_head_that_is_not_finite_is_refused():
    """Issue 54 item 7: a head matrix of NaN was accepted (its cells normalised to zero, silently)."""
    from vpr.head import Head, decode_head, encode_head

    parts = [{"block": 0, "channels": 3, "grid": [1, 1], "weight": 1}]
    good = Head([np.eye(3, dtype=np.float32)])
    assert np.array_equal(decode_head(encode_head(good), parts, "m.onnx").maps[0], np.eye(3))
    with pytest.raises(ConfigError, match="m.onnx: the fine-tuned head holds NaN or Inf values"):
        decode_head(encode_head(Head([np.full((3, 3), np.nan, np.float32)])), parts, "m.onnx")
