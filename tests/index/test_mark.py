"""Without its completeness mark the log cannot prove it is whole (issue 54 item 3): an index that has
had changes loads only with the operator's `--accept-missing-mark`, which says what it cannot check; the
mark's and the log's numbers are bounded when read; CURRENT and the manifest are checked before use."""

import json
import re

import pytest

from tests.helpers import log_changes
from vpr.cli import main as cli
from vpr.errors import VprIndexError
from vpr.index import Index

MISSING = "wal.mark is missing, so the log cannot be checked for completeness"


@pytest.fixture()
def changed(index_copy, city):
    """index_copy with 8 additions and 2 removals logged (10 lines after the header), mark and all."""
    return index_copy, log_changes(index_copy, city, 8, lambda added: [added[2], 3])


@pytest.mark.parametrize(
    "damage",
    [
        lambda lines: lines[: len(lines) // 2],
        lambda lines: [],
        lambda lines: lines[:-1],
        lambda lines: lines[1:],
        lambda lines: lines,
    ],
    ids=["cut at half", "emptied", "last line deleted", "header deleted", "intact"],
)
def test_a_log_without_its_mark_is_refused_unless_the_operator_accepts(changed, damage, capsys):
    index_copy, _ = changed
    log, mark = index_copy / "live" / "wal.log", index_copy / "live" / "wal.mark"
    lines = log.read_bytes().splitlines(keepends=True)
    log.write_bytes(b"".join(damage(lines)))
    mark.unlink()
    with pytest.raises(VprIndexError, match=re.escape(MISSING)) as err:
        Index.load(index_copy)
    assert "--accept-missing-mark" in str(err.value) and "\n" not in str(err.value)
    assert cli(["serve", str(index_copy), "--port", "0"]) == 2
    assert MISSING in capsys.readouterr().err


def test_with_the_operators_word_the_log_loads_as_it_is_and_the_next_change_marks_it(
    changed, monkeypatch, vpr_log
):
    index_copy, added = changed
    (index_copy / "live" / "wal.mark").unlink()
    monkeypatch.setenv("VPR_ACCEPT_MISSING_MARK", "1")
    with Index.load(index_copy) as index:
        assert index.live.seq == 10 and len(index) == 40 + 8 - 2
        assert "loading without its completeness mark (--accept-missing-mark): 10 change(s)" in vpr_log.text
        assert "changes lost from its end cannot be detected" in vpr_log.text
        assert index.remove(added[0])
    monkeypatch.delenv("VPR_ACCEPT_MISSING_MARK")
    assert json.loads((index_copy / "live" / "wal.mark").read_text())["seq"] == 11
    with Index.load(index_copy) as index:  # marked again: no word needed, and checked again
        assert index.live.seq == 11
    log = index_copy / "live" / "wal.log"
    log.write_bytes(b"".join(log.read_bytes().splitlines(keepends=True)[:-1]))
    with pytest.raises(VprIndexError, match="the log ends at sequence number 10 but 11 was acknowledged"):
        Index.load(index_copy)


def test_strays_without_a_mark_are_not_called_unacknowledged(changed, monkeypatch, vpr_log):
    index_copy, added = changed
    log = index_copy / "live" / "wal.log"
    log.write_bytes(b"".join(log.read_bytes().splitlines(keepends=True)[:4]))  # the header and 3 lines
    (index_copy / "live" / "wal.mark").unlink()
    monkeypatch.setenv("VPR_ACCEPT_MISSING_MARK", "1")
    with Index.load(index_copy) as index:
        assert index.live.seq == 3 and index.next_id() == added[-1] + 1  # no id handed out again
    assert "acknowledged ones whose log lines are gone" in vpr_log.text
    assert "never acknowledged (a crash" not in vpr_log.text


@pytest.mark.parametrize(
    "mark, problem",
    [
        ({"seq": 10, "next_id": 2**63, "checked_from": 0}, "from 0 to 9223372036854775807"),
        ({"seq": -1, "next_id": 48, "checked_from": 0}, "from 0 to"),
        ({"seq": 10, "next_id": 48, "checked_from": 12}, "checked_from beyond"),
        ({"seq": True, "next_id": 48, "checked_from": 0}, "needs integer seq"),
    ],
)
def test_the_marks_numbers_are_bounded_when_read(changed, mark, problem):
    index_copy, _ = changed
    (index_copy / "live" / "wal.mark").write_text(json.dumps(mark))
    with pytest.raises(VprIndexError, match="completeness mark is damaged") as err:
        Index.load(index_copy)
    assert problem in str(err.value)


@pytest.mark.parametrize(
    "current, problem",
    [
        (b"\xff\xfev0001\n", "does not name a version of this folder"),
        (b"/etc\n", "does not name a version of this folder"),
        (b"../other/v0001\n", "does not name a version of this folder"),
        (b"v0009\n", "names v0009, which has no manifest.json"),
    ],
)
def test_current_names_a_version_of_this_folder_only(index_copy, current, problem, capsys):
    (index_copy / "CURRENT").write_bytes(current)
    with pytest.raises(VprIndexError, match=re.escape(problem)):
        Index.load(index_copy)
    assert cli(["serve", str(index_copy), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert problem in err and "Traceback" not in err


@pytest.mark.parametrize(
    "edit, problem",
    [
        (lambda m: m.pop("config"), "config and config.bovw must be objects"),
        (lambda m: m["config"].pop("bovw"), "config and config.bovw must be objects"),
        (lambda m: m.update(folded_seq="x"), 'folded_seq must be an integer from 0 to 2**63-1, got "x"'),
        (lambda m: m.update(next_id=2**64), "next_id must be an integer"),
        (lambda m: m.update(files=[]), "files must be an object"),
    ],
)
def test_a_damaged_manifest_is_one_line_naming_what(index_copy, edit, problem, capsys):
    path = index_copy / "v0001" / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    with pytest.raises(VprIndexError, match=re.escape(problem)):
        Index.load(index_copy)
    assert cli(["serve", str(index_copy), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert problem in err and "Traceback" not in err


def test_a_manifest_that_is_not_utf8_is_one_line(index_copy, capsys):
    (index_copy / "v0001" / "manifest.json").write_bytes(b'{"format": "\xff"}')
    with pytest.raises(VprIndexError, match="unreadable manifest"):
        Index.load(index_copy)
