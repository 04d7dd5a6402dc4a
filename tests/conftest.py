"""Shared fixtures: a synthetic city, its indexes and a trained model, built once per session; a private
copy of the index per test.

Layout: tests/<package>/test_<module>.py tests <package>/<module>.py (tests/test_<module>.py for vpr/,
tests/<package>/test_<package>.py for a package's __init__), helpers several modules share are in
tests/helpers.py, fixtures in the conftest.py of the folder that uses them; end-to-end tests of a real
`vpr serve` process are in tests/service/test_live_server.py."""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import pytest

from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.index import build
from vpr.log import logger


def pytest_configure(config) -> None:
    """The models are exported from their weights wheels into a cache of this run, as on a fresh machine
    (a cache left by earlier runs would hide an export that no longer works); VPR_MODELS set by the caller
    is kept. Processes the tests start (vpr serve) inherit it."""
    if "VPR_MODELS" not in os.environ:
        os.environ["VPR_MODELS"] = config._vpr_models = tempfile.mkdtemp(prefix="vpr-models-")


def pytest_unconfigure(config) -> None:
    """The run's own model cache goes with it (one made by pytest_configure, never the caller's)."""
    made = getattr(config, "_vpr_models", None)
    if made is not None:
        shutil.rmtree(made, ignore_errors=True)
        os.environ.pop("VPR_MODELS", None)


@pytest.fixture(scope="session")
def city(tmp_path_factory) -> Path:
    """A 40-place synthetic city (seed 11: used only here)."""
    return synth_main(SynthConfig(places=40, seed=11), tmp_path_factory.mktemp("city"))


@pytest.fixture(scope="session")
def city_index(city, tmp_path_factory) -> Path:
    """The default index of the city (with the learned global descriptor)."""
    out = tmp_path_factory.mktemp("index")
    build.main(config.resolve("default"), load_dataset(city), out)
    return out


@pytest.fixture(scope="session")
def classic_index(city, tmp_path_factory) -> Path:
    """The city indexed with the local-feature methods only (`vpr index --no-cnn`)."""
    out = tmp_path_factory.mktemp("classic")
    build.main(config.resolve("default", {"learned": {"enabled": False}}), load_dataset(city), out)
    return out


@pytest.fixture()
def index_copy(city_index, tmp_path) -> Path:
    """A private copy of the city's index, for a test that changes it."""
    dst = tmp_path / "index"
    shutil.copytree(city_index, dst)
    return dst


@pytest.fixture(scope="session")
def trained_model(city, tmp_path_factory) -> tuple[Path, Path]:
    """(run directory, exported ONNX model) of a 2-epoch `vpr train --head netvlad` on the city (needs
    torch), exported with --force (a 2-epoch NetVLAD need not beat the default descriptor)."""
    pytest.importorskip("torch", reason="the train extra (torch) is not installed")
    run = tmp_path_factory.mktemp("run")
    opts = json.dumps({"head": "netvlad", "input_size": [160, 120], "cache_refresh": 10, "epochs": 2})
    assert cli(["train", "--db", str(city), "--out", str(run), "--set", opts]) == 0
    state = json.loads((run / "state.json").read_text())
    assert state["epoch"] == 2 and len(state["history"]) == 3 and (run / "best.safetensors").is_file()
    model = run / "model.onnx"
    assert cli(["export", str(run), "--out", str(model), "--pca-dim", "32", "--force"]) == 0
    return run, model


@pytest.fixture()
def vpr_log(caplog, monkeypatch):
    """caplog for vpr's own log lines, whether or not an earlier CLI call set up its stderr handler (a cli()
    call inside the test turns propagation off again: read capsys there)."""
    monkeypatch.setattr(logger, "propagate", True)
    caplog.set_level(logging.INFO, logger="vpr")
    return caplog
