"""training.train: resume, the cached frozen prefix, fine-tuning."""

import json

import numpy as np
import pytest

from vpr.cli import main as cli
from vpr.datasets import load_dataset

torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")


def test_resume_continues_from_the_last_epoch(trained_model, city):
    run, _ = trained_model
    assert cli(["train", "--db", str(city), "--out", str(run), "--epochs", "3"]) == 0
    history = json.loads((run / "state.json").read_text())["history"]
    assert [h["epoch"] for h in history] == [0, 1, 2, 3]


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
    conf = {"head": "netvlad", "input_size": [96, 64], "epochs": 1, "train_blocks": 1, "cache_refresh": 4}
    conf["num_hard"] = 3
    conf["cache_frozen"] = False
    best = train.main(ds, tmp_path / "run", conf)
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert best.is_file() and state["epoch"] == 1 and state["history"][1]["loss"] is not None
