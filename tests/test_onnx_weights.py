"""vpr.onnx_weights: an ONNX file's weights read from its protobuf wire format, against the onnx
package's own reading (an independent reference)."""

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the onnx package (train extra) is the reference")
from onnx import TensorProto, helper, numpy_helper

from vpr.onnx_weights import _tensor, float_tensors, nonfinite


def test_the_default_models_weights_are_onnx_s_own():
    from vpr.models import default_model

    path = default_model()
    mine = dict(float_tensors(path))
    ref = {
        t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer if t.data_type == 1
    }
    assert len(ref) > 50 and all(np.array_equal(mine[k].reshape(v.shape), v) for k, v in ref.items())
    assert nonfinite(path) == []


@pytest.mark.parametrize(
    "dtype, raw",
    # float16 values outside raw_data are stored in int32_data, not a float field: raw only
    [(TensorProto.FLOAT, True), (TensorProto.FLOAT, False), (TensorProto.DOUBLE, True)]
    + [(TensorProto.DOUBLE, False), (TensorProto.FLOAT16, True)],
)
def test_a_tensor_in_each_layout_reads_as_onnx_reads_it(raw, dtype):
    values = np.array([1.5, np.nan, -2.0, np.inf], {1: np.float32, 11: np.float64, 10: np.float16}[dtype])
    t = helper.make_tensor("t", dtype, [4], values.tobytes() if raw else values.tolist(), raw=raw)
    name, got = _tensor(memoryview(t.SerializeToString()))
    assert name == "t" and np.array_equal(got, numpy_helper.to_array(t), equal_nan=True)


def test_a_constant_nodes_tensor_is_read_and_a_truncated_file_refused(tmp_path):
    w = numpy_helper.from_array(np.array([1.0, np.inf], np.float32), "c")
    node = helper.make_node("Constant", [], ["k"], value=w)
    graph = helper.make_graph([node], "g", [], [helper.make_tensor_value_info("k", TensorProto.FLOAT, [2])])
    path = tmp_path / "m.onnx"
    onnx.save(helper.make_model(graph), str(path))
    assert nonfinite(path) == [("c", 1)]
    path.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(ValueError, match="truncated"):
        nonfinite(path)
