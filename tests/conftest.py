"""Shared fixtures: a synthetic city and its index, built once per session; paths to ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

from vpr import config
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.index import build

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared(name: str) -> Path:
    """A folder of ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (only present next to the project checkout)")
    return path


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
    build.main(config.resolve("default", {"global": {"enabled": False}}), load_dataset(city), out)
    return out
