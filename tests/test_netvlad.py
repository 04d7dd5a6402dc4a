"""NetVLAD: GPS mining, the ranking loss, ONNX parity, and train -> export -> index -> query -> serve."""

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")

from training.loss import ranking_loss
from training.mining import GPSMiner, needs_refresh
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.images import read_gray

from .conftest import shared


def test_mining_respects_the_gps_radii():
    xb = np.array([[0.0, 0], [5, 0], [9.9, 0], [15, 0], [26, 0], [40, 0], [100, 0]])
    xq = np.array([[0.0, 0]])
    m = GPSMiner(xb, xq, num_candidates=3, num_hard=2, seed=0)
    assert m.positives[0].tolist() == [0, 1, 2]  # <= 10 m; 15 m is neither positive nor negative
    assert m.negatives(0).tolist() == [4, 5, 6]  # > 25 m only
    cache = np.array([[0.0], [0], [0], [0], [0.1], [0.5], [0.2]])
    hard = m.hard_negatives(0, np.array([0.0]), cache)
    assert hard.tolist() == [4, 6]  # the two negatives nearest in descriptor space
    assert m.previous_hard[0].tolist() == [4, 6]  # remembered for the next mining round
    assert m.best_positive(0, np.array([0.0]), np.array([[1.0], [0.2], [0.9], [0], [0], [0], [0]])) == 1
    assert [needs_refresh(s, 100) for s in (0, 1, 99, 100, 200)] == [True, False, False, True, True]
    assert m.trainable().tolist() == [0]


def test_ranking_loss_hand_computed():
    q = torch.tensor([0.0, 0.0])
    pos = torch.tensor([[0.3, 0.0], [0.1, 0.0]])  # best positive: d^2 = 0.01
    neg = torch.tensor([[0.0, 0.2], [0.5, 0.0], [0.0, 0.1]])  # d^2 = 0.04, 0.25, 0.01
    # hinge(0.01 + 0.1 - d^2) summed: 0.07 + 0 + 0.1
    assert float(ranking_loss(q, pos, neg, 0.1)) == pytest.approx(0.17)


@pytest.fixture(scope="module")
def trained_model(city, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    opts = json.dumps({"input_size": [160, 120], "cache_refresh": 10, "epochs": 2})
    assert cli(["train", "--db", str(city), "--out", str(run), "--set", opts]) == 0
    state = json.loads((run / "state.json").read_text())
    assert state["epoch"] == 2 and len(state["history"]) == 3 and (run / "best.safetensors").is_file()
    model = run / "model.onnx"
    assert cli(["export", str(run), "--out", str(model), "--pca-dim", "32"]) == 0
    return run, model


def test_resume_continues_from_the_last_epoch(trained_model, city):
    run, _ = trained_model
    assert cli(["train", "--db", str(city), "--out", str(run), "--epochs", "3"]) == 0
    history = json.loads((run / "state.json").read_text())["history"]
    assert [h["epoch"] for h in history] == [0, 1, 2, 3]


def test_onnx_is_single_file_with_metadata_and_matches_torch(trained_model):
    import onnx

    from training.export import build_model, parity
    from training.train import backbone_features, default_conf, fit_whitening

    run, _ = trained_model
    model = run / "parity.onnx"  # exported from the run as it is now (another test may have resumed it)
    assert cli(["export", str(run), "--out", str(model), "--pca-dim", "32"]) == 0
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


def test_netvlad_index_query_and_serve(trained_model, city, tmp_path, capsys):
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
    assert out["matches"][0]["id"] == 6 and out["timings_ms"]["netvlad"] > 0
    report_dir = tmp_path / "eval"
    assert cli(["eval", str(index), str(city), "--out", str(report_dir), "--methods", "netvlad,fused"]) == 0
    report = json.loads((report_dir / "results.json").read_text())
    r1 = {(r["method"], r["stage"]): r["recall"]["1"] for r in report["results"]}
    assert r1[("netvlad", "rerank")] >= 0.9 and r1[("fused", "rerank")] >= 0.9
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


def test_netvlad_on_an_index_without_it(classic_index, city, capsys):
    q = min((city / "images" / "test" / "queries").glob("*.jpg"))
    assert cli(["query", str(classic_index), str(q), "--method", "netvlad"]) == 2
    assert "no NetVLAD descriptors" in capsys.readouterr().err


def test_export_errors(tmp_path, capsys):
    assert cli(["export", str(tmp_path), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "not a training run" in capsys.readouterr().err
    assert cli(["export", "--init-only", "--out", str(tmp_path / "m.onnx")]) == 2
    assert "--init-only needs --db" in capsys.readouterr().err


def test_training_options_are_checked_before_any_work(city, tmp_path, capsys):
    run = tmp_path / "run"
    for opts, message in [
        ('{"epochs": 0}', "epochs must be an integer >= 1, got 0"),
        ('{"lr": "fast"}', "lr must be a number > 0, got 'fast'"),
        ('{"input_size": [10, 10]}', "input_size must be [width, height], integers >= 32"),
        ('{"neg_radius_m": 5}', "neg_radius_m must be larger than pos_radius_m"),
        ('{"epoch": 3}', "unknown training options ['epoch']"),
    ]:
        assert cli(["train", "--db", str(city), "--out", str(run), "--set", opts]) == 2
        assert message in capsys.readouterr().err, opts
    assert not run.exists()


def test_cached_frozen_prefix_gives_the_full_forward_pass(city):
    """Fine-tuning the last blocks on cached maps of the frozen part is exact, not an approximation."""
    from training.model import NetVLADModel
    from training.train import Describer

    paths = {"db": [im.path for im in load_dataset(city).database[:6]]}
    model = NetVLADModel(8)
    cached = Describer(model, paths, (96, 64), 2, torch.device("cpu"), cache_frozen=True).all("db")
    full = Describer(model, paths, (96, 64), 2, torch.device("cpu"), cache_frozen=False).all("db")
    np.testing.assert_allclose(cached, full, atol=1e-5)
    assert not model.training  # BatchNorm statistics stay frozen during training


def test_fine_tuning_backbone_blocks_runs(city, tmp_path):
    """train_blocks > 0 without a feature cache (the GPU setting) trains through the backbone."""
    from training import train

    ds = load_dataset(city)
    ds.database, ds.queries = ds.database[:12], ds.queries[:12]
    conf = {"input_size": [96, 64], "epochs": 1, "train_blocks": 1, "cache_refresh": 4, "num_hard": 3}
    conf["cache_frozen"] = False
    best = train.main(ds, tmp_path / "run", conf)
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert best.is_file() and state["epoch"] == 1 and state["history"][1]["loss"] is not None


def test_netvlad_indexed_on_ray_into_milvus_matches_exact_search(trained_model, city, tmp_path):
    from vpr.images import read_gray
    from vpr.index import Index
    from vpr.retrieval import Retriever

    from .test_scale import _same_up_to_ties

    _, model = trained_model
    out = tmp_path / "index"
    args = ["--netvlad", str(model), "--backend", "milvus", "--engine", "ray"]
    assert cli(["index", str(city), "--out", str(out), *args]) == 0
    with Index.load(out) as index:
        assert index.backend.name == "milvus" and "netvlad" in index.globals
        r = Retriever(index)
        for q in sorted((city / "images" / "test" / "queries").glob("*.jpg"))[:8]:
            qf, _ = r.encode(read_gray(q))
            _same_up_to_ties(r.shortlist(qf, "netvlad", 10), r.shortlist(qf, "netvlad", 10, stage="exact"))
