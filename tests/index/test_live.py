"""vpr.index.live: the write-ahead log (checksums, torn tails, sequence numbers across compaction)."""

import pytest

from tests.helpers import add_features
from vpr.datasets import load_dataset
from vpr.errors import VprIndexError
from vpr.images import read_image
from vpr.index import Index
from vpr.index.compact import main as compact
from vpr.index.live import encode_record, parse_record
from vpr.retrieval import Retriever


def test_torn_log_line_is_ignored(index_copy):
    log = index_copy / "live" / "wal.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_bytes(b'{"seq":1,"op":"remove","id":2}\n{"seq":2,"op":"rem')
    index = Index.load(index_copy)
    assert index.live.removed == {2} and len(index) == 39


def test_changes_after_compaction_survive_a_restart(index_copy, city):
    img = read_image(load_dataset(city).queries[0].path)
    with Index.load(index_copy) as index:
        added = [add_features(index, Retriever(index).encode(img)[0], "added.jpg") for _ in range(3)]
        assert index.remove(added[1])
    compact(index_copy)
    with Index.load(index_copy) as index:
        new = add_features(index, Retriever(index).encode(img)[0], "added.jpg")
        assert index.remove(3)
    assert new == added[-1] + 1  # never a reissued id
    with Index.load(index_copy) as index:  # the restart
        assert index.get(new) is not None and index.get(new)["name"] == "added.jpg"
        assert index.get(3) is None
        assert index.next_id() == new + 1
    assert compact(index_copy).name == "v0003"


def test_a_torn_tail_is_cut_before_the_next_append(index_copy, city):
    log = index_copy / "live" / "wal.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_bytes(b'{"seq":1,"op":"remove","id":2}\n{"seq":3,"op":"add","id":42,"row":{"na')
    img = read_image(load_dataset(city).queries[0].path)
    with Index.load(index_copy) as index:
        assert index.live.removed == {2}
        new = add_features(index, Retriever(index).encode(img)[0], "added.jpg")
    lines = log.read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == 3  # the torn bytes are gone, the new line starts clean
    with Index.load(index_copy) as index:  # the restart after a kill -9: the acknowledged add is there
        assert index.get(new)["name"] == "added.jpg" and index.live.removed == {2}


def test_a_damaged_record_is_refused_by_line(index_copy):
    good = encode_record({"seq": 1, "op": "remove", "id": 2})
    flipped = good.replace(b'"id":2', b'"id":3')  # still valid JSON, but not what was written
    log = index_copy / "live" / "wal.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_bytes(
        good + b"\n" + flipped + b"\n" + encode_record({"seq": 3, "op": "remove", "id": 4}) + b"\n"
    )
    with pytest.raises(VprIndexError, match=r"wal.log: line 2 fails its checksum; the log is damaged"):
        Index.load(index_copy)


@pytest.mark.parametrize(
    "line, problem",
    [
        (b"[]", "not an operation"),
        (b"{}", "needs integer seq and id"),
        (b'{"seq":1,"op":"add","id":5}', "an add without its row"),
        (b"\xff\xfe", "not JSON"),
    ],
)
def test_malformed_records_are_one_line_errors(line, problem):
    with pytest.raises(VprIndexError, match=f"line 7 is corrupt \\({problem}"):
        parse_record(line, "wal.log: line 7")


def test_records_round_trip_with_their_checksum():
    op = {"seq": 9, "op": "add", "id": 12, "row": {"name": "x", "lat": 1.5}}
    assert parse_record(encode_record(op), "here") == op
    assert parse_record(b'{"seq":1,"op":"remove","id":2}', "here")["id"] == 2  # older logs: no crc
