"""vpr.api, used only through the public names of `vpr`: the README's example as written, and what a
script meets (inputs of every kind, changes under the writer lock, errors as one line)."""

import contextlib
import importlib
import io
import os
import re
import shutil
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


def test_the_readme_example_runs_as_written(city, tmp_path, monkeypatch):
    shutil.copytree(city, tmp_path / "city")
    queries = query_paths(city)
    shutil.copyfile(queries[4], tmp_path / "query.jpg")
    shutil.copyfile(queries[7], tmp_path / "new.jpg")
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(readme_example(), "README.md", "exec"), {})  # noqa: S102 - the README's own example
    printed = out.getvalue().splitlines()
    assert printed[0].startswith("4 ") and len(printed) >= 6  # the query's own place first, then the rest
    recall = eval(printed[-1])  # the example prints {(method, stage): R@1}
    assert recall[("fused", "rerank")] >= 0.9 and recall[("fused", "ann")] >= 0.8
    with vpr.open("city.idx") as index:
        assert len(index) == 40 and index.get(40) is None  # added, then removed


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
