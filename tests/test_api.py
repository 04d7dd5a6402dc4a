"""vpr.api, used only through the public names of `vpr`: the README's example as written, and what a
script meets (inputs of every kind, changes under the writer lock, errors as one line)."""

import importlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vpr
from tests.helpers import query_paths

ROOT = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### Python") :]
    return re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)


def test_the_readme_example_runs_as_written_as_a_script(city, tmp_path):
    """Saved as example.py and run with `python example.py`, as a user would: no `__main__` guard, so the
    build's worker processes must not run the script again (they did: the index in use, BrokenProcessPool)."""
    shutil.copytree(city, tmp_path / "city")
    queries = query_paths(city)
    shutil.copyfile(queries[4], tmp_path / "query.jpg")
    shutil.copyfile(queries[7], tmp_path / "new.jpg")
    (tmp_path / "example.py").write_text(readme_example())
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "example.py"],
        check=False,
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "in use by" not in out.stderr and "BrokenProcessPool" not in out.stderr
    printed = out.stdout.splitlines()
    assert printed[0].startswith("4 ") and len(printed) >= 6  # the query's own place first, then the rest
    recall = eval(printed[-1])  # the example prints {(method, stage): R@1}
    assert recall[("fused", "rerank")] >= 0.9 and recall[("fused", "ann")] >= 0.8
    with vpr.open(tmp_path / "city.idx") as index:
        assert len(index) == 40 and index.get(40) is None  # added, then removed


HOST = """
import json, os, sys
import cv2, faiss, numpy
from threadpoolctl import threadpool_info
import vpr

def host():
    blas = {i["filepath"]: i["num_threads"] for i in threadpool_info()}
    env = {k: v for k, v in os.environ.items() if k != "VPR_MODELS"}
    return {"env": env, "blas": blas, "cv2": cv2.getNumThreads(), "omp": faiss.omp_get_max_threads()}

before = host()
vpr.build(sys.argv[1], "built.idx", options={"learned": {"enabled": False}}, workers=2)
vpr.build(sys.argv[1], "inline.idx", options={"learned": {"enabled": False}}, workers=1)
after_build = host()
from vpr.runtime import query_threads
with vpr.open(sys.argv[2]) as index:
    index.query(sys.argv[3])
    with query_threads():
        inside = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
print(json.dumps([before, after_build, host(), inside]))
"""


def test_a_library_leaves_its_host_s_environment_and_thread_pools_alone(city, city_index, tmp_path):
    """import vpr, a build with worker processes, a build in this process and queries: the host's
    environment, BLAS/OpenMP/OpenCV thread counts are the same after as before; inside a query numpy's and
    OpenCV's BLAS run one thread each (faiss keeps its own)."""
    unset = ("VPR_QUERY_BLAS_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    unset += ("OMP_WAIT_POLICY", "OPENBLAS_THREAD_TIMEOUT")
    env = {k: v for k, v in os.environ.items() if k not in unset} | {"PYTHONPATH": str(ROOT)}
    (tmp_path / "host.py").write_text(HOST)
    args = [sys.executable, "host.py", str(city), str(city_index), str(query_paths(city)[3])]
    out = subprocess.run(
        args, check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-2000:]
    before, after_build, after, inside = json.loads(out.stdout.strip().splitlines()[-1])
    for later in (after_build, after):  # libraries loaded later (libgomp of faiss) are not the host's
        assert {k: v for k, v in later.items() if k != "blas"} == {
            k: v for k, v in before.items() if k != "blas"
        }
        assert all(later["blas"][p] == n for p, n in before["blas"].items())
    assert not any(k in before["env"] for k in unset)
    numpy_blas = [p for p in inside if "numpy" in p]
    if (os.cpu_count() or 1) > 1:
        assert all(before["blas"][p] > 1 for p in numpy_blas)  # the libraries' own default: one per core
    assert numpy_blas and all(inside[p] == 1 for p in numpy_blas)
    assert all(inside[p] == 1 for p in inside if "opencv" in p)
    assert all(inside[p] == before["blas"][p] for p in inside if "faiss" in p)


def test_public_names_are_declared_once_and_resolve():
    assert set(vpr.__all__) >= {"build", "open", "evaluate", "read_dataset", "Index", "Result", "Match"}
    for name in vpr.__all__:
        assert getattr(vpr, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        vpr.nope  # noqa: B018
    importlib.import_module("vpr.evaluation")  # the module of `vpr eval` does not shadow the function
    assert callable(vpr.evaluate) and vpr.evaluate.__module__ == "vpr.api"


def test_queries_from_paths_bytes_and_arrays_agree_and_bad_inputs_are_one_line(city_index, city):
    import cv2

    path = query_paths(city)[2]
    with vpr.open(city_index) as index:
        assert index.methods == ("bovw", "vlad", "learned", "fused") and "v0001" in repr(index)
        a = index.query(path, top_k=3)
        b = index.query(path.read_bytes(), top_k=3)
        c = index.query(cv2.imread(str(path)), top_k=3, method="netvlad")
        assert [m.id for m in a.matches] == [m.id for m in b.matches] and a.matches[0].id == 2
        assert c.matches[0].id == 2 and isinstance(a.estimate, vpr.Estimate)
        assert index.to_dict(a)["matches"][0]["id"] == 2
        with pytest.raises(vpr.VprError, match="expected a uint8 image"):
            index.query(np.zeros((4, 4), np.float32))
        with pytest.raises(vpr.VprError, match="not a readable image"):
            index.query(b"hello")
        with pytest.raises(vpr.VprError, match="unsupported method 'magic'"):
            index.query(path, method="magic")
        assert index.remove(12345) is False


def test_changes_take_the_writer_lock_and_see_other_writers(index_copy, city):
    from vpr.index import writer_lock

    new = query_paths(city)[9]
    with vpr.open(index_copy) as a, vpr.open(index_copy) as b:
        first = a.add(new, lat=55.7, lon=13.2)
        second = b.add(new.read_bytes(), lat=55.7, lon=13.2, name="again.jpg")  # b replays a's line first
        assert second == first + 1 and b.get(first) is not None
        with (
            writer_lock(index_copy, "another writer"),
            pytest.raises(vpr.VprError, match="in use by another"),
        ):
            a.remove(first)
        assert a.remove(first) is True and b.remove(first) is False
    with pytest.raises(vpr.VprError, match="give both lat and lon"), vpr.open(index_copy) as c:
        c.add(new, lat=1.0)


def test_build_and_evaluate_keep_their_report_when_asked(city, tmp_path):
    ds = vpr.read_dataset(city)
    version = vpr.build(ds, tmp_path / "idx", preset="small", options={"learned": {"enabled": False}})
    assert version.name == "v0001" and os.listdir(tmp_path / "idx")
    report = vpr.evaluate(tmp_path / "idx", ds, out=tmp_path / "report", limit=5, methods=("bovw",))
    assert (tmp_path / "report" / "results.json").is_file() and report["num_queries"] == 5


def test_a_reload_for_another_writer_waits_for_the_query_in_flight(index_copy, city, monkeypatch):
    """Another writer changed the index, so an addition through this Index reloads it first: a query
    running on the loaded version from another thread ends on it (it is not closed under the query),
    and the reload and the addition come after."""
    import threading
    import time

    from vpr.retrieval import Retriever

    queries = query_paths(city)
    order, inside, go_on = [], threading.Event(), threading.Event()
    real = Retriever.rerank

    def slow_rerank(self, *a, **k):
        inside.set()
        go_on.wait(10)
        return real(self, *a, **k)

    with vpr.open(index_copy) as a, vpr.open(index_copy) as b:
        b.add(queries[8], lat=55.7, lon=13.2)  # a has not replayed this line: its next change reloads
        monkeypatch.setattr(Retriever, "rerank", slow_rerank)
        q = threading.Thread(target=lambda: order.append(("query", len(a.query(queries[3]).matches))))
        q.start()
        inside.wait(10)
        w = threading.Thread(target=lambda: order.append(("added", a.add(queries[9], lat=55.7, lon=13.2))))
        w.start()
        time.sleep(0.2)
        assert order == []  # the reload waits for the query's read
        go_on.set()
        q.join(30)
        w.join(30)
        assert order[0] == ("query", 10) and order[1][0] == "added"
        assert len(a) == len(b) + 1  # a reloaded b's addition, then made its own
