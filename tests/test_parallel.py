"""vpr.parallel: the Ray engine builds the same index as the local one."""

from __future__ import annotations

import numpy as np

from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.index import Index, build


def test_ray_engine_builds_the_same_index(city, city_index, tmp_path):
    out = tmp_path / "ray"
    build.main(config.resolve("default"), load_dataset(city), out, workers=2, engine="ray")
    with Index.load(city_index) as a, Index.load(out) as b:
        assert list(a.images) == list(b.images)  # same ids, names, paths, positions
        np.testing.assert_allclose(a.vectors("vlad"), b.vectors("vlad"), atol=1e-5)
        for x, y in zip(a.ivf.arrays().values(), b.ivf.arrays().values()):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        for name in ("offsets", "kpts", "words", "desc"):
            np.testing.assert_array_equal(
                np.asarray(getattr(a.local, name)), np.asarray(getattr(b.local, name))
            )
        assert a.manifest["config"] == b.manifest["config"] and a.manifest["counts"] == b.manifest["counts"]


def test_an_unreachable_ray_cluster_is_a_one_line_error(city, tmp_path, capsys):
    args = ["index", str(city), "--out", str(tmp_path / "x"), "--engine", "ray", "--address", "127.0.0.1:1"]
    assert cli(args) == 2
    assert "no Ray cluster answers at 127.0.0.1:1" in capsys.readouterr().err
