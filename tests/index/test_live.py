"""vpr.index.live and vpr.index.wal: the write-ahead log (checksums, torn tails, sequence numbers across
compaction) and its replay."""

import json
import re
import time

import pytest

from tests.helpers import add_features, log_changes
from vpr.datasets import load_dataset
from vpr.errors import VprIndexError
from vpr.images import read_image
from vpr.index import Index
from vpr.index.compact import main as compact
from vpr.index.wal import encode_record, parse_record
from vpr.retrieval import Retriever


@pytest.fixture()
def legacy(monkeypatch):
    """Logs written by hand below have no completeness mark, as logs written before marks: loading them
    needs the operator's word (--accept-missing-mark)."""
    monkeypatch.setenv("VPR_ACCEPT_MISSING_MARK", "1")


def test_torn_log_line_is_ignored(index_copy, legacy):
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


def test_a_torn_tail_is_cut_before_the_next_append(index_copy, city, legacy):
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


def test_a_damaged_record_is_refused_by_line(index_copy, legacy):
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
        (b"{}", "needs integer seq from 1 and id from 0"),
        (b'{"seq":0,"op":"remove","id":5}', "needs integer seq from 1"),
        (
            b'{"seq":1,"op":"remove","id":9223372036854775808}',
            "needs integer seq from 1 and id from 0, both to 9223372036854775807",
        ),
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


def test_a_new_log_starts_with_its_format_and_then_every_line_needs_its_checksum(index_copy):
    with Index.load(index_copy) as index:
        assert index.remove(2)
    log = index_copy / "live" / "wal.log"
    first, record, end = log.read_bytes().split(b"\n")
    assert first == b'{"format":"vpr-wal","version":2}' and end == b""
    # one flipped byte in the key name would have disabled the check in a log of the old format
    log.write_bytes(first + b"\n" + record.replace(b'"crc"', b'"crd"') + b"\n")
    with pytest.raises(VprIndexError, match=r"wal.log: line 2 has no checksum; the log is damaged"):
        Index.load(index_copy)


def test_a_repeated_line_is_applied_once_and_a_reused_sequence_number_is_refused(index_copy, legacy):
    remove2 = encode_record({"seq": 1, "op": "remove", "id": 2})
    log = index_copy / "live" / "wal.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_bytes(remove2 + b"\n" + remove2 + b"\n")
    with Index.load(index_copy) as index:
        assert index.live.removed == {2} and index.live.seq == 1 and len(index) == 39
    compact(index_copy)
    log.write_bytes(remove2 + b"\n")  # the old line back after compaction: inert, never re-applied
    with Index.load(index_copy) as index:
        assert index.get(2) is None and len(index) == 39 and index.num_added == 0
    other = encode_record({"seq": 2, "op": "remove", "id": 5})
    log.write_bytes(other + b"\n" + encode_record({"seq": 2, "op": "remove", "id": 6}) + b"\n")
    with pytest.raises(VprIndexError, match="line 2 reuses sequence number 2 for another change"):
        Index.load(index_copy)


def test_a_log_that_is_not_a_file_refuses_to_load(index_copy, capsys):
    from vpr.cli import main as cli

    (index_copy / "live" / "wal.log").mkdir(parents=True)
    with pytest.raises(VprIndexError, match="the write-ahead log is not a regular file"):
        Index.load(index_copy)
    assert cli(["serve", str(index_copy), "--port", "0"]) == 2
    assert "the write-ahead log is not a regular file" in capsys.readouterr().err


def test_compaction_makes_the_new_version_durable_before_it_empties_the_log(index_copy, monkeypatch):
    import os

    with Index.load(index_copy) as index:
        assert index.remove(2)
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(
        os, "fsync", lambda fd: events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))) or real_fsync(fd)
    )
    monkeypatch.setattr(
        os, "replace", lambda a, b: events.append(("replace", str(a), str(b))) or real_replace(a, b)
    )
    version = compact(index_copy)
    log_emptied = next(i for i, e in enumerate(events) if e[0] == "replace" and e[2].endswith("wal.log"))
    renamed = next(i for i, e in enumerate(events) if e[0] == "replace" and e[2] == str(version))
    staging = events[renamed][1]
    synced = {e[1] for e in events[:renamed] if e[0] == "fsync"}
    files = {str(p).replace(str(version), staging) for p in version.rglob("*")}
    assert files <= synced and staging in synced  # every file and folder of the version, before its rename
    after = [e for e in events[renamed:log_emptied] if e[0] == "fsync"]
    assert ("fsync", str(index_copy.resolve())) in after  # the rename itself, before the log is emptied
    current = next(i for i, e in enumerate(events) if e[0] == "replace" and e[2].endswith("CURRENT"))
    assert renamed < current < log_emptied
    assert oct(version.stat().st_mode & 0o777) == oct(0o777 & ~_umask())  # not mkdtemp's 0o700


def _umask() -> int:
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_staging_folders_of_a_killed_build_are_removed_by_the_next_writer(index_copy):
    from vpr.index import writer_lock

    (index_copy / ".tmp-abc123").mkdir()
    (index_copy / ".tmp-abc123" / "vectors.npy").write_bytes(b"half written")
    with writer_lock(index_copy, "vpr compact"):
        assert not (index_copy / ".tmp-abc123").exists()


def test_a_compaction_that_runs_out_of_space_names_the_file_and_leaves_the_index(index_copy, monkeypatch):
    import errno

    import numpy as np

    from vpr.cli import main as cli

    with Index.load(index_copy) as index:
        assert index.remove(2)
    real_save = np.save

    def full(path, *args, **kwargs):
        if str(path).endswith("vectors.npy"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(path, *args, **kwargs)

    monkeypatch.setattr(np, "save", full)
    with pytest.raises(VprIndexError, match=r"vlad/vectors.npy: cannot write \(No space left on device\)"):
        compact(index_copy)
    assert not list(index_copy.glob(".tmp-*")) and (index_copy / "CURRENT").read_text().strip() == "v0001"
    assert cli(["compact", str(index_copy)]) == 2
    with Index.load(index_copy) as index:
        assert index.get(2) is None and index.live.seq == 1  # the logged removal is still there


@pytest.fixture()
def logged(index_copy, city):
    """index_copy with 4 acknowledged additions and 2 removals (one of an addition): 6 log lines."""
    return index_copy, log_changes(index_copy, city, 4, lambda added: [added[1], 5])


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda data: b"", "the log ends at sequence number 0 but 6 was acknowledged (6 acknowledged"),
        (lambda data: data.split(b"\n")[0] + b"\n", "ends at sequence number 0 but 6 was acknowledged"),
        (lambda data: data[: len(data) // 2], "acknowledged change(s) missing: the log was emptied, cut"),
        (lambda data: None, "the log ends at sequence number 0 but 6 was acknowledged"),
    ],
    ids=["emptied", "header only", "cut at half", "missing"],
)
def test_a_log_that_lost_acknowledged_changes_refuses_to_load(logged, damage, message):
    """Issue 41: an emptied or header-only log had lost 103 additions silently, a log cut at 50% 59 of them
    with only a torn-line warning; the mark outside the log now says how many are gone."""
    index_copy, _ = logged
    log = index_copy / "live" / "wal.log"
    data = damage(log.read_bytes())
    log.unlink() if data is None else log.write_bytes(data)
    with pytest.raises(VprIndexError, match=re.escape(message)):
        Index.load(index_copy)


def test_a_line_deleted_from_the_middle_is_a_gap_that_names_itself(logged):
    index_copy, _ = logged
    log = index_copy / "live" / "wal.log"
    lines = log.read_bytes().split(b"\n")
    log.write_bytes(b"\n".join(lines[:3] + lines[4:]))  # the header, seq 1-2, then seq 4...
    with pytest.raises(
        VprIndexError, match=r"line 4: sequence number 4 where 3 was expected: 1 change\(s\) missing"
    ):
        Index.load(index_copy)


def test_without_its_format_line_the_log_still_needs_every_checksum(logged):
    """Issue 41: deleting the format line turned the CRC rule off, so an edited removal loaded silently."""
    index_copy, _ = logged
    log = index_copy / "live" / "wal.log"
    lines = log.read_bytes().split(b"\n")
    log.write_bytes(b"\n".join(lines[1:]))
    with pytest.raises(VprIndexError, match="the log's format line is missing"):
        Index.load(index_copy)
    edited = [parse_record(ln, "x") for ln in lines[1:-1]]
    edited[-1]["id"] = 7  # the removal of #5 moved to #7, written without its crc
    body = [encode_record(op) for op in edited[:-1]] + [json.dumps(edited[-1]).encode()]
    log.write_bytes(lines[0] + b"\n" + b"\n".join(body) + b"\n")
    with pytest.raises(VprIndexError, match="line 7 has no checksum"):
        Index.load(index_copy)


def test_ids_are_never_handed_out_twice_even_when_files_outlive_their_log_line(logged, city, vpr_log):
    """Issue 41: with wal.log missing, id 40 was handed out again over the acknowledged addition's files.
    A feature file with no log line (written, never acknowledged) is reported and its id skipped."""
    index_copy, added = logged
    feats = index_copy / "live" / "feats"
    stray = feats / f"{added[-1] + 3}.npz"
    stray.write_bytes((feats / f"{added[0]}.npz").read_bytes())
    img = read_image(load_dataset(city).queries[0].path)
    with Index.load(index_copy) as index:
        assert "1 feature file(s) with no log line (e.g. feats/" in vpr_log.text
        new = add_features(index, Retriever(index).encode(img)[0], "new.jpg")
    assert new == added[-1] + 4 and stray.is_file()
    with Index.load(index_copy) as index:
        assert index.get(new)["name"] == "new.jpg" and index.get(added[0])["name"] == "a0.jpg"


def test_compaction_keeps_the_mark_consistent(logged):
    index_copy, added = logged
    compact(index_copy)
    assert (index_copy / "live" / "wal.log").read_bytes() == b""
    with Index.load(index_copy) as index:  # an empty log after compaction is complete: nothing lost
        assert index.get(added[0]) is not None and index.get(5) is None
        assert index.next_id() == added[-1] + 1


def test_an_empty_features_file_of_an_addition_is_one_line_naming_it(index_copy, city):
    img = read_image(load_dataset(city).queries[0].path)
    with Index.load(index_copy) as index:
        new = add_features(index, Retriever(index).encode(img)[0], "added.jpg")
        path = index.log.features_path(new)
    path.write_bytes(b"")  # a disk that lost the file's blocks
    with pytest.raises(VprIndexError, match=f"features of added image {new} unreadable") as err:
        Index.load(index_copy)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_an_addition_whose_exif_position_is_out_of_range_is_refused(index_copy, tmp_path):
    from tests.helpers import jpg
    from vpr.errors import ImageError
    from vpr.index import additions

    path = jpg(
        tmp_path / "far.jpg", {1: "N", 2: (55.0, 0.0, 0.0), 3: "E", 4: (200.0, 0.0, 0.0)}, size=(320, 240)
    )
    with Index.load(index_copy) as index:
        with pytest.raises(ImageError, match=r"EXIF GPS position \(55, 200\) is out of range") as err:
            additions.prepare(index, path.read_bytes(), "far.jpg", "far.jpg")
        assert err.value.status == 422 and len(index) == 40


def test_an_addition_that_cannot_be_logged_leaves_no_file_and_no_state(index_copy, city, monkeypatch):
    """vpr.index.writer: its features are written first, the log line last; a failing log line (a full
    disk) removes the features again, and nothing was applied in memory or handed an id for good."""
    from vpr.errors import StorageError
    from vpr.index.wal import LiveLog

    img = read_image(load_dataset(city).queries[0].path)
    with Index.load(index_copy) as index:
        qf = Retriever(index).encode(img)[0]
        before = (len(index), index.next_id())

        def full(self, op):
            raise StorageError("no space left on device")

        monkeypatch.setattr(LiveLog, "append", full)
        with pytest.raises(StorageError, match="no space"):
            add_features(index, qf, "lost.jpg")
        assert (len(index), index.next_id()) == before
        assert not list((index_copy / "live" / "feats").glob("*.npz"))
        monkeypatch.undo()
        assert add_features(index, qf, "kept.jpg") == before[1]
    with Index.load(index_copy) as index:
        assert index.get(before[1])["name"] == "kept.jpg"


def test_an_addition_waits_for_the_query_in_flight_and_the_next_query_sees_it(index_copy, city, monkeypatch):
    """One lock per index (vpr.index.rwlock), taken by the retriever and by Index.add themselves: an
    addition made from another thread while a query is between its shortlist and its re-ranking waits
    for that query, so the query never sees the arrays change under it; the next query finds it."""
    import threading

    img = read_image(load_dataset(city).queries[0].path)
    order, inside, go_on = [], threading.Event(), threading.Event()
    with Index.load(index_copy) as index:
        retriever = Retriever(index)
        qf = retriever.encode(img)[0]
        real = Retriever.rerank

        def slow_rerank(self, *a, **k):
            inside.set()
            go_on.wait(10)
            order.append("query re-ranked")
            return real(self, *a, **k)

        monkeypatch.setattr(Retriever, "rerank", slow_rerank)
        q = threading.Thread(target=lambda: order.append(len(retriever.query(img).matches)))
        q.start()
        inside.wait(10)
        w = threading.Thread(target=lambda: order.append(("added", add_features(index, qf, "twin.jpg"))))
        w.start()
        time.sleep(0.1)
        assert order == []  # the addition waits for the query's read
        go_on.set()
        q.join(30)
        w.join(30)
        assert order[:2] == ["query re-ranked", 10] and order[-1][0] == "added"
        monkeypatch.undo()
        assert retriever.query(img).matches[0].name == "twin.jpg"  # the same features: it ranks first
