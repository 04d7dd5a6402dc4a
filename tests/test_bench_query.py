"""bench.run query's --set: the query options it times, checked before the index loads."""

import argparse

import pytest

from bench.speed import bench_query


@pytest.mark.parametrize(
    ("given", "message"),
    [
        (
            '{"query": {"tiebreak": {"overlap": 3}}}',
            "error: query.tiebreak.overlap must be true or false, got 3",
        ),
        ('{"tiebreak": {}}', "error: --set: query options go under \"query\", got ['tiebreak']"),
        ("{x", "error: --set: not valid JSON"),
    ],
)
def test_a_bad_query_option_fails_in_one_line_before_the_index_loads(tmp_path, given, message):
    args = argparse.Namespace(
        set=given,
        index=str(tmp_path / "no-index"),
        queries=str(tmp_path),
        data=str(tmp_path),
        n=1,
        modes="auto",
    )
    with pytest.raises(SystemExit) as exc:
        bench_query(args)
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)
