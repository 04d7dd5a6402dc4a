"""`vpr models export` (training.model_export): a torch module with its model card, checked against torch;
an index built with it answers, serves and compacts; a model without a card is refused in one line."""

import json

import numpy as np
import pytest

from tests.helpers import query_paths
from vpr.cli import main as cli
from vpr.images import read_image

torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")

ENTRY = "tests.training.tiny_model:TinyNet"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "tiny.onnx"
    assert (
        cli(
            [
                "models",
                "export",
                ENTRY,
                "--out",
                str(out),
                "--long-side",
                "128",
                "--name",
                "tiny",
                "--source",
                "tests",
                "--licence",
                "MIT",
            ]
        )
        == 0
    )
    return out


def test_the_export_carries_its_card_and_equals_torch(tiny, city):
    from tests.training.tiny_model import TinyNet
    from vpr.learned import LearnedEncoder

    enc = LearnedEncoder(tiny)
    card = enc.meta
    assert (
        card["kind"] == "global" and card["dim"] == 24 and card["input"] == {"long_side": 128, "multiple": 16}
    )
    assert card["colour"] == "rgb" and card["licence"] == "MIT" and enc.describe().startswith("tiny (24-d")
    images = [read_image(p) for p in query_paths(city)[:4]]
    ours = enc(images)
    model = TinyNet().eval()
    with torch.no_grad():
        ref = torch.cat([model(torch.from_numpy(enc.preprocess(im))[None]) for im in images]).numpy()
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    assert float(np.abs(ours - ref).max()) < 1e-5


def test_a_fixed_size_grey_export(tmp_path):
    from vpr.learned import LearnedEncoder

    out = tmp_path / "grey.onnx"
    args = [
        "models",
        "export",
        ENTRY,
        "--out",
        str(out),
        "--input-size",
        "96x64",
        "--colour",
        "grey",
        "--name",
        "g",
    ]
    assert cli([*args, "--mean", "0.5,0.5,0.5", "--std", "0.25,0.25,0.25"]) == 0
    enc = LearnedEncoder(out)
    assert enc.meta["input"] == {"size": [96, 64]} and not enc.colour and enc.meta["std"] == [0.25] * 3
    x = enc.preprocess(np.full((30, 40, 3), 255, np.uint8))
    assert x.shape == (3, 64, 96) and np.allclose(x, 2.0)  # (1 - 0.5) / 0.25


def test_an_index_with_the_model_queries_serves_and_compacts(tiny, city, tmp_path):
    from fastapi.testclient import TestClient

    import vpr
    from service.config import Settings
    from service.main import create_app

    idx = tmp_path / "idx"
    assert cli(["index", str(city), "--out", str(idx), "--model", str(tiny), "--no-xfeat"]) == 0
    manifest = json.loads((idx / "v0001" / "manifest.json").read_text())
    assert manifest["model"]["name"] == "tiny" and manifest["model"]["kind"] == "global"
    with vpr.open(idx) as index:
        res = index.query(query_paths(city)[3], method="learned", rerank=False)
        assert len(res.matches) > 0
    with TestClient(create_app(Settings(index=str(idx)))) as c:
        r = c.post("/v1/query", files={"image": ("q.jpg", query_paths(city)[5].read_bytes())})
        assert r.status_code == 200, r.text
        r = c.post(
            "/v1/images",
            files={"image": ("n.jpg", query_paths(city)[6].read_bytes())},
            data={"lat": "55.8", "lon": "13.3"},
        )
        assert r.status_code == 201
    assert cli(["compact", str(idx)]) == 0
    with vpr.open(idx) as index:
        assert len(index) == 41 and index.query(query_paths(city)[6], method="learned").matches


def test_a_model_without_a_card_and_a_bad_entry_are_one_line(tiny, city, tmp_path, capsys):
    import onnx

    bare = onnx.load(str(tiny))
    del bare.metadata_props[:]
    onnx.save(bare, str(tmp_path / "bare.onnx"))
    assert (
        cli(["index", str(city), "--out", str(tmp_path / "i"), "--model", str(tmp_path / "bare.onnx")]) != 0
    )
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("vpr: error: ") and "carries no model card" in err and "vpr models export" in err
    for entry, message in (
        ("tests.training.tiny_model:not_a_module", "not a torch.nn.Module"),
        ("nope", "package.module:name"),
    ):
        assert (
            cli(
                [
                    "models",
                    "export",
                    entry,
                    "--out",
                    str(tmp_path / "x.onnx"),
                    "--long-side",
                    "64",
                    "--name",
                    "x",
                ]
            )
            != 0
        )
        assert message in capsys.readouterr().err
