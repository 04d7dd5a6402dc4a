"""training.export: single-file ONNX that matches torch, indexed and served."""

import json
import shutil

import pytest

from tests.helpers import shared
from vpr.cli import main as cli
from vpr.images import read_gray

torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")


def test_onnx_is_single_file_with_metadata_and_matches_torch(trained_model):
    import onnx

    from training.conf import default_conf
    from training.export import build_model, parity
    from training.features import backbone_features, fit_whitening

    run, _ = trained_model
    model = run / "parity.onnx"  # exported from the run as it is now (another test may have resumed it)
    assert cli(["export", str(run), "--out", str(model), "--pca-dim", "32", "--force"]) == 0
    proto = onnx.load(str(model))
    meta = json.loads({p.key: p.value for p in proto.metadata_props}["vpr"])
    assert meta["input_size"] == [160, 120] and meta["dim"] == 32 and meta["trained"] is True
    assert not list(model.parent.glob("*.data"))  # no external data file
    conf = {**default_conf, **json.loads((run / "run.json").read_text())["conf"]}
    torch_model, db = build_model(run, None, conf)
    with torch.no_grad():
        fit_whitening(
            torch_model, torch_model.pool(backbone_features(torch_model, db, (160, 120))).numpy(), 32
        )
    try:
        grays = [read_gray(p) for p in sorted(shared("sacre_coeur").glob("*.jpg"))[:3]]
    except pytest.skip.Exception:
        grays = [read_gray(p) for p in db[:3]]
    assert parity(model, torch_model.eval(), grays) >= 0.9999


def test_trained_model_index_query_and_serve_under_the_old_names(trained_model, city, tmp_path, capsys):
    from fastapi.testclient import TestClient

    from service.config import Settings
    from service.main import create_app

    _, model = trained_model
    index = tmp_path / "index"
    assert cli(["index", str(city), "--out", str(index), "--netvlad", str(model)]) == 0
    q = sorted((city / "images" / "test" / "queries").glob("*.jpg"))[6]
    capsys.readouterr()
    assert cli(["query", str(index), str(q), "--method", "netvlad", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["matches"][0]["id"] == 6 and out["timings_ms"]["learned"] > 0  # netvlad: learned's old name
    report_dir = tmp_path / "eval"
    # the model was trained on the city: its queries are refused, or scored with --allow-overlap
    args = ["eval", str(index), str(city), "--out", str(report_dir), "--methods", "netvlad,fused"]
    assert cli(args) == 2
    assert "40 of 40 queries were used to train the index's learned descriptor" in capsys.readouterr().err
    assert cli([*args, "--allow-overlap"]) == 0
    report = json.loads((report_dir / "results.json").read_text())
    r1 = {(r["method"], r["stage"]): r["recall"]["1"] for r in report["results"]}
    assert report["queries_in_training"] == 40 and report["queries_in_database"] == 0
    assert r1[("learned", "rerank")] >= 0.9 and r1[("fused", "rerank")] >= 0.9
    shutil.copytree(index, tmp_path / "served")
    with TestClient(create_app(Settings(index=str(tmp_path / "served")))) as client:
        r = client.post("/v1/query", files={"image": ("q.jpg", q.read_bytes())}, data={"method": "netvlad"})
        assert r.status_code == 200 and r.json()["matches"][0]["id"] == 6
        new = client.post(
            "/v1/images", files={"image": ("n.jpg", q.read_bytes())}, data={"lat": "1", "lon": "1"}
        )
        assert new.status_code == 201
    assert cli(["compact", str(tmp_path / "served")]) == 0
    assert (min((tmp_path / "served").glob("v0002")) / "netvlad" / "model.onnx").is_file()
