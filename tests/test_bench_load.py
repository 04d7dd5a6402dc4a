"""bench.load: each level pools its interleaved rounds, so a machine that slows between rounds slows the
capacity and the load alike; bad options fail in one line before any server starts."""

import subprocess
import sys

import pytest

from bench.load import pooled, schedule


def _round(clients, requests, wall_s, cpu_s, status=None, latency=100.0):
    return {
        "clients": clients,
        "requests": requests,
        "status": status or {200: requests},
        "wall_s": wall_s,
        "latencies_ms": [latency] * requests,
        "server_cpu_s": cpu_s,
        "client_cpu_s": 0.01 * requests,
    }


def test_levels_pool_their_rounds_and_a_slower_round_does_not_decide_the_ratio():
    # the second round ran on a machine twice as slow: every level took twice the CPU and the wall time
    runs = {
        1: [_round(1, 10, 2.0, 2.0), _round(1, 10, 4.0, 4.0, latency=300.0)],
        8: [_round(8, 20, 2.0, 3.6), _round(8, 20, 4.0, 7.2, {200: 19, 503: 1})],
    }
    one, eight = pooled(runs, cores=2)
    assert one["capacity_qps"] == pytest.approx(2 * 20 / 6.0, abs=0.01)  # 0.3 CPU-seconds a query pooled
    assert one["of_capacity"] == pytest.approx(20 / 6.0 / (2 * 20 / 6.0), abs=1e-3)
    assert eight["throughput_qps"] == pytest.approx(40 / 6.0, abs=0.01)
    assert eight["of_capacity"] == pytest.approx(1.0, abs=1e-3)
    assert eight["of_capacity_by_round"] == [1.0, 1.0]  # each round against its own single client
    assert eight["rounds"] == 2 and eight["requests"] == 40 and eight["errors"] == 1
    assert eight["status"] == {200: 39, 503: 1}
    assert eight["server_busy_cores"] == pytest.approx(10.8 / 6.0, abs=0.01)
    assert one["latency_ms"]["p50"] == 200.0 and one["latency_ms"]["p99"] == 300.0


def test_every_other_round_runs_the_levels_in_reverse_so_a_steady_drift_cancels():
    order = schedule([1, 8, 32], 4)
    assert order == [1, 8, 32, 32, 8, 1, 1, 8, 32, 32, 8, 1]
    places = {c: [i for i, x in enumerate(order) if x == c] for c in (1, 8, 32)}
    assert {sum(p) / len(p) for p in places.values()} == {5.5}  # the same mean place in the run
    assert schedule([1, 8], 1) == [1, 8]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--clients", "1,a"], "error: --clients takes comma-separated integers, got '1,a'"),
        (["--clients", "1,8,8"], "error: --clients takes distinct levels >= 1, got '1,8,8'"),
        (["--rounds", "0"], "error: --rounds and --requests must be >= 1"),
        ([], "error: no-such-index: no such index directory"),
    ],
)
def test_bad_options_fail_in_one_line_before_a_server_starts(tmp_path, argv, message):
    cmd = [sys.executable, "-m", "bench.load", "no-such-index", str(tmp_path), *argv]
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines()[-1].endswith(message), r.stderr
