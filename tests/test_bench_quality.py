"""bench.quality's options: a bad --set or --sets fails in one line, before any index is built."""

import argparse

import pytest

from bench.quality import bench_quality


def _args(tmp_path, **kw):
    base = {"data": str(tmp_path / "data"), "work": str(tmp_path / "work"), "preset": "default"}
    return argparse.Namespace(**{**base, "swapped": False, "sets": None, "set": None, "rebuild": False, **kw})


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ('{"xfeat": {"long_side": 8}}', "error: xfeat.long_side must be an integer >= 32, got 8"),
        ("{x", "error: --set: not valid JSON"),
        ('{"xfeat": {"side": 480}}', "error: unknown"),
    ],
)
def test_a_bad_set_option_fails_in_one_line_before_any_set_loads(tmp_path, given, message):
    with pytest.raises(SystemExit) as exc:
        bench_quality(_args(tmp_path, set=given))
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)
    assert not (tmp_path / "work").exists()


def test_an_unknown_set_name_lists_the_sets(tmp_path, monkeypatch):
    from bench import quality

    monkeypatch.setattr(
        quality, "dev_sets", lambda data: {"lund": (None, 25.0), "fordham_places": (None, 25.0)}
    )
    with pytest.raises(SystemExit, match=r"^unknown set\(s\) nope; valid: lund, fordham_places$"):
        bench_quality(_args(tmp_path, sets="lund,nope"))


def test_the_city_set_is_rendered_once_with_strong_appearance_change(tmp_path):
    """--city N: a generated city of N places, one database and one query image each, its queries under
    appearance change 2.5; rendered under the work folder once, reused after; --city 0 adds nothing."""
    from bench.quality import CITY_APPEARANCE, city_set

    assert city_set(tmp_path, 0) == {}
    ((name, (ds, radius)),) = city_set(tmp_path, 4).items()
    assert name == "city" and ds.name == "synthetic city (4 places, appearance 2.5)" and radius == 25.0
    assert len(ds.database) == 4 and len(ds.queries) == 4
    root = tmp_path / f"city_4_appearance_{CITY_APPEARANCE}"
    first = sorted(p.stat().st_mtime_ns for p in root.rglob("*.jpg"))
    assert len(first) == 8
    city_set(tmp_path, 4)
    assert sorted(p.stat().st_mtime_ns for p in root.rglob("*.jpg")) == first  # not rendered again
