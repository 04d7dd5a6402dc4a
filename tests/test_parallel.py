"""vpr.parallel: the Ray engine builds the same index as the local one, in-process and on a cluster of
a head and a worker node started as separate processes."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.index import Index, build


def assert_same_vlad(a, b) -> None:
    """The two indexes' VLAD vectors rank alike: their similarities agree. The vectors themselves are
    in PCA axes, and with 40 images several eigenvalues are so close that rounding in another process
    (another BLAS thread count on a Ray node) turns the axes within their span: the coordinates differ,
    the similarities do not."""
    va, vb = a.vectors("vlad"), b.vectors("vlad")
    assert va.shape == vb.shape
    np.testing.assert_allclose(va @ va.T, vb @ vb.T, atol=2e-3)


def test_ray_engine_builds_the_same_index(city, city_index, tmp_path):
    out = tmp_path / "ray"
    build.main(config.resolve("default"), load_dataset(city), out, workers=2, engine="ray")
    with Index.load(city_index) as a, Index.load(out) as b:
        assert list(a.images) == list(b.images)  # same ids, names, paths, positions
        assert_same_vlad(a, b)
        for x, y in zip(a.ivf.arrays().values(), b.ivf.arrays().values()):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        np.testing.assert_array_equal(a.local.offsets, b.local.offsets)
        for name in ("kpts", "words", "desc"):
            np.testing.assert_array_equal(
                np.asarray(getattr(a.local, name).rows), np.asarray(getattr(b.local, name).rows)
            )
        assert a.manifest["config"] == b.manifest["config"] and a.manifest["counts"] == b.manifest["counts"]


def test_an_unreachable_ray_cluster_is_a_one_line_error(city, tmp_path, capsys):
    args = ["index", str(city), "--out", str(tmp_path / "x"), "--engine", "ray", "--address", "127.0.0.1:1"]
    assert cli(args) == 2
    assert "no Ray cluster answers at 127.0.0.1:1" in capsys.readouterr().err


class RayCluster:
    """A Ray head and a worker node as separate `ray start --block` processes on loopback."""

    def __init__(self, tmp):
        from service.process import free_port

        self.port, self.procs = free_port(), []
        self.address = f"127.0.0.1:{self.port}"
        ray = [str(Path(sys.executable).parent / "ray"), "start", "--block", "--num-cpus", "1"]
        common = ["--include-dashboard", "false", "--disable-usage-stats", "--node-ip-address", "127.0.0.1"]
        self._start([*ray, "--head", "--port", str(self.port), "--temp-dir", str(tmp), *common[:3]])
        self._start([*ray, "--address", self.address, *common[3:]])

    def _start(self, cmd):
        self.procs.append(
            subprocess.Popen(
                cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
            )
        )

    def wait_for_nodes(self, n: int, timeout: float = 90) -> None:
        code = f"import ray; ray.init(address='{self.address}', logging_level='ERROR'); print(len([x for x in ray.nodes() if x['Alive']]))"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            out = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
            )
            if out.stdout.strip() == str(n):
                return
            time.sleep(2)
        raise RuntimeError(f"the Ray cluster at {self.address} did not get {n} nodes")

    def stop(self) -> None:
        for p in self.procs:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                if p.poll() is None:
                    os.killpg(p.pid, sig)
                    try:
                        p.wait(timeout=15)
                    except subprocess.TimeoutExpired:
                        continue


def _ray_worker_pids() -> list[int]:
    out = subprocess.run(
        ["pgrep", "-f", "ray::_RayWorker"], capture_output=True, text=True, check=False
    ).stdout
    return [int(x) for x in out.split()]


def test_a_ray_cluster_of_two_nodes_builds_the_same_index_despite_a_killed_worker(city, city_index):
    pytest.importorskip("ray", reason="the scale extra (ray) is not installed")
    tmp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths must fit
    cluster = RayCluster(tmp)
    out = tmp / "index"
    try:
        cluster.wait_for_nodes(2)
        build = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "vpr.cli",
                "index",
                str(city),
                "--out",
                str(out),
                "--engine",
                "ray",
                "--address",
                cluster.address,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 120
        while not (pids := _ray_worker_pids()) and time.monotonic() < deadline and build.poll() is None:
            time.sleep(0.2)
        assert pids, "no Ray worker ever ran"
        time.sleep(1)  # mid-build: a job in flight
        os.kill(pids[0], signal.SIGKILL)
        _, err = build.communicate(timeout=300)
        assert build.returncode == 0, err[-2000:]
        assert "Ray cluster at " + cluster.address in err
        with Index.load(city_index) as a, Index.load(out) as b:
            assert list(a.images) == list(b.images)
            assert_same_vlad(a, b)
            np.testing.assert_allclose(a.vectors("learned"), b.vectors("learned"), atol=1e-5)
            assert a.manifest["counts"] == b.manifest["counts"]
    finally:
        cluster.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def test_a_local_ray_that_times_out_starting_is_started_once_more_then_refused_in_one_line(monkeypatch):
    """Ray raises a bare Exception when its raylet is slow to start on a loaded machine: once more, then a
    one-line ConfigError (never a traceback); a cluster address is not retried."""
    from vpr import parallel
    from vpr.errors import ConfigError

    calls = []

    class FakeRay:
        def __init__(self, failures):
            self.failures = failures

        def init(self, **kw):
            calls.append("init")
            if len(calls) <= self.failures:
                raise Exception("The current node timed out during startup. This could happen because ...")  # noqa: TRY002 - as Ray does

        def shutdown(self):
            calls.append("shutdown")

    parallel._init_ray(FakeRay(1), {"num_cpus": 2}, None)
    assert calls == ["init", "shutdown", "init"]
    calls.clear()
    with pytest.raises(ConfigError) as exc:
        parallel._init_ray(FakeRay(5), {"num_cpus": 2}, None)
    assert str(exc.value) == (
        "cannot start or reach Ray (local): The current node timed out during startup. This could happen "
        "because ..."
    )
    assert calls.count("init") == 2
    calls.clear()
    with pytest.raises(ConfigError, match=r"^cannot start or reach Ray \(ray://h:10001\): The current"):
        parallel._init_ray(FakeRay(5), {"address": "ray://h:10001"}, "ray://h:10001")
    assert calls.count("init") == 1
