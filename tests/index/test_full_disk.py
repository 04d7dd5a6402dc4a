"""A full disk or an unwritable mark never poisons the log (issue 54 item 2): a change that is not
acknowledged leaves no line behind, the next change takes the next sequence number, and the index loads
after any such sequence. Injected ENOSPC at each write of an append, and a real full tmpfs."""

import errno
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from tests.helpers import add_features
from vpr.datasets import load_dataset
from vpr.errors import StorageError, VprIndexError
from vpr.images import read_image
from vpr.index import Index
from vpr.index import wal as wal_module


@pytest.fixture()
def qf(city, index_copy):
    from vpr.retrieval import Retriever

    with Index.load(index_copy) as index:
        return Retriever(index).encode(read_image(load_dataset(city).queries[0].path))[0]


def _enospc_on(monkeypatch, name: str):
    """write_durable raises ENOSPC (as it would on a full disk) for files called name."""
    real = wal_module.write_durable

    def full(path, data):
        if Path(path).name == name:
            raise StorageError.of(path, OSError(errno.ENOSPC, "No space left on device"))
        return real(path, data)

    monkeypatch.setattr(wal_module, "write_durable", full)


@pytest.mark.parametrize("change", ["remove", "add"])
def test_a_change_whose_mark_cannot_be_written_leaves_no_line(index_copy, qf, monkeypatch, change):
    log = index_copy / "live" / "wal.log"
    with Index.load(index_copy) as index:
        first = add_features(index, qf, "first.jpg")  # seq 1
        before = log.read_bytes()
        _enospc_on(monkeypatch, "wal.mark")
        with pytest.raises(StorageError, match=r"wal.mark: cannot write \(No space left on device\)"):
            index.remove(3) if change == "remove" else add_features(index, qf, "lost.jpg")
        assert log.read_bytes() == before  # the line is cut back off
        assert index.live.seq == 1 and index.get(3) is not None and len(index) == 41
        assert sorted(p.stem for p in (index_copy / "live" / "feats").glob("*.npz")) == [str(first)]
        monkeypatch.undo()
        assert index.remove(4)  # the next change: the next sequence number, no reuse
        second = add_features(index, qf, "second.jpg")
        assert second == first + 1 and index.live.seq == 3
    with Index.load(index_copy) as index:  # the restart loads, every acknowledged change in place
        assert index.live.seq == 3 and index.get(4) is None and index.get(3) is not None
        assert index.get(second)["name"] == "second.jpg" and index.next_id() == second + 1


def test_a_failed_line_write_and_a_failed_fsync_leave_no_line(index_copy, qf, monkeypatch):
    log = index_copy / "live" / "wal.log"
    with Index.load(index_copy) as index:
        assert index.remove(1)
        before = log.read_bytes()
        real = os.fsync

        def failing(fd):
            if os.readlink(f"/proc/self/fd/{fd}").endswith("wal.log"):
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(fd)

        monkeypatch.setattr(os, "fsync", failing)
        with pytest.raises(StorageError, match=r"wal.log: cannot write \(No space left on device\)"):
            index.remove(2)
        monkeypatch.undo()
        assert log.read_bytes() == before and index.live.seq == 1
        assert index.remove(2) and index.live.seq == 2
    with Index.load(index_copy) as index:
        assert index.live.removed == {1, 2}


def test_a_mark_that_is_a_folder_refuses_the_change_and_the_load_by_name(index_copy, qf):
    with Index.load(index_copy) as index:
        assert index.remove(1)
    mark = index_copy / "live" / "wal.mark"
    mark.unlink()
    mark.mkdir()
    with pytest.raises(VprIndexError, match="wal.mark: the log's completeness mark is not a regular file"):
        Index.load(index_copy)


def test_a_log_that_cannot_be_cut_back_takes_no_more_changes(index_copy, qf, monkeypatch, vpr_log):
    """Should even the cut fail, the log refuses every later change (its line may be replayed on restart,
    so the addition's files stay) instead of handing its sequence number out again."""
    real_truncate = os.ftruncate

    def stuck(fd, size):
        raise OSError(errno.EIO, "Input/output error")

    with Index.load(index_copy) as index:
        assert index.remove(5)  # seq 1, marked
        _enospc_on(monkeypatch, "wal.mark")
        monkeypatch.setattr(os, "ftruncate", stuck)
        with pytest.raises(StorageError, match="cannot write"):
            new = index.next_id()
            add_features(index, qf, "limbo.jpg")
        monkeypatch.setattr(os, "ftruncate", real_truncate)
        assert "could not be cut off the log either" in vpr_log.text
        monkeypatch.undo()
        with pytest.raises(
            StorageError, match="no change is taken until the service or command is restarted"
        ):
            index.remove(3)
        assert index.log.features_path(new).is_file()
    with Index.load(index_copy) as index:  # restarted: the line is replayed, as a lost answer would be
        assert index.get(new)["name"] == "limbo.jpg" and index.live.seq == 2
        assert index.remove(3) and index.live.seq == 3


@pytest.fixture()
def tmpfs(tmp_path):
    """A 48 MiB tmpfs (root only; skipped where mounting is not allowed)."""
    where = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    where.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=48m", "tmpfs", str(where)], check=False, capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip() or done.returncode}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _fill(folder: Path) -> Path:
    """Fill the file system of folder to the last byte; the filler file."""
    filler = folder / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        for chunk in (1 << 16, 1):  # big blocks, then byte by byte to the last one
            try:
                while os.write(fd, b"\0" * chunk):
                    pass
            except OSError:
                pass
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_under_the_service_refuses_changes_and_loses_nothing(index_copy, city, tmpfs):
    """The service on a 100% full disk: a removal, an addition and a compaction are refused (507, one
    line), the log and the served version are as they were, and once space is back the next change takes
    the next sequence number and a restart loads everything acknowledged."""
    import cv2

    from service.config import Settings
    from service.main import create_app
    from tests.helpers import query_paths

    index = tmpfs / "index"
    shutil.copytree(index_copy, index)
    photo = cv2.imencode(".jpg", cv2.flip(cv2.imread(str(query_paths(city)[0])), 1))[1].tobytes()
    form = {"lat": "55.8", "lon": "13.3", "name": "new.jpg"}
    with TestClient(create_app(Settings(index=str(index), compact_after_changes=0))) as c:
        assert c.delete("/v1/images/1").status_code == 200  # seq 1
        r = c.post("/v1/images", files={"image": ("new.jpg", photo)}, data=form)
        assert r.status_code == 201, r.text
        added = r.json()["id"]  # seq 2
        log = (index / "live" / "wal.log").read_bytes()
        filler = _fill(tmpfs)
        r = c.delete("/v1/images/2")
        assert r.status_code == 507 and "No space left on device" in r.json()["detail"], r.text
        r = c.post("/v1/images", files={"image": ("lost.jpg", photo)}, data=form)
        assert r.status_code == 507 and "\n" not in r.json()["detail"], r.text
        assert c.post("/v1/admin/compact").json()["started"] is True
        for _ in range(200):
            status = c.get("/v1/admin/compact").json()
            if not status["running"]:
                break
            import time

            time.sleep(0.1)
        assert "error" in status["last"] and status["index_version"] == "v0001"
        assert (index / "CURRENT").read_text().strip() == "v0001"
        assert sorted(p.name for p in index.glob("v0*")) == ["v0001"]  # nothing half published stays
        assert (index / "live" / "wal.log").read_bytes() == log
        filler.unlink()
        assert c.delete("/v1/images/2").status_code == 200  # seq 3, the next one
        assert c.get("/v1/images/2").status_code == 404 and c.get(f"/v1/images/{added}").status_code == 200
    with Index.load(index) as loaded:
        assert loaded.live.seq == 3 and loaded.live.removed == {1, 2} and loaded.get(added) is not None
        assert loaded.next_id() == added + 1
