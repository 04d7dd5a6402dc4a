"""vpr.datasets.mat: Pittsburgh/Tokyo .mat files."""

import numpy as np
import pytest
import scipy.io

from vpr.datasets import ground_truth, load_dataset
from vpr.errors import DatasetError


def _dbstruct(path, utm_db, utm_q):
    s = {
        "whichSet": "test",
        "dbImage": np.array([f"db/{i:03d}.jpg" for i in range(utm_db.shape[1])], dtype=object),
        "utmDb": utm_db,
        "qImage": np.array([f"q/{i:03d}.jpg" for i in range(utm_q.shape[1])], dtype=object),
        "utmQ": utm_q,
        "numDb": utm_db.shape[1],
        "numQ": utm_q.shape[1],
        "posDistThr": 25.0,
        "posDistSqThr": 625.0,
        "nonTrivPosDistSqThr": 100.0,
    }
    scipy.io.savemat(path, {"dbStruct": s})


def test_pittsburgh_mat(tmp_path):
    utm_db = np.array([[585000.0, 585100.0, 585010.0], [4477000.0, 4477000.0, 4477000.0]])
    _dbstruct(tmp_path / "pitts30k_test.mat", utm_db, np.array([[585005.0], [4477000.0]]))
    ds = load_dataset(tmp_path / "pitts30k_test.mat")
    assert ds.format == "mat" and len(ds.database) == 3 and len(ds.queries) == 1
    assert ds.database[0].zone == "17T" and ds.database[0].lat == pytest.approx(40.44, abs=0.01)
    assert ds.database[1].path == tmp_path / "db" / "001.jpg"
    assert ground_truth(ds, 25)[0].tolist() == [0, 2]


def test_corrupt_and_wrong_mat(tmp_path):
    (tmp_path / "bad.mat").write_bytes(b"MATLAB 5.0 MAT-file garbage" + bytes(200))
    with pytest.raises(DatasetError, match="not a readable MATLAB file"):
        load_dataset(tmp_path / "bad.mat")
    scipy.io.savemat(tmp_path / "other.mat", {"x": np.ones(3)})
    with pytest.raises(DatasetError, match="no 'dbStruct' variable"):
        load_dataset(tmp_path / "other.mat")
    _dbstruct(tmp_path / "short.mat", np.ones((2, 3)), np.ones((3, 1)))
    with pytest.raises(DatasetError, match="utmQ"):
        load_dataset(tmp_path / "short.mat")
