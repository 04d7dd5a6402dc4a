"""vpr.datasets: loading by name or detection, missing and empty paths."""

import pytest

from vpr.datasets import detect_format, load_dataset
from vpr.errors import DatasetError


def test_missing_and_empty_paths(tmp_path):
    with pytest.raises(DatasetError, match="no such file or folder"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="the folder is empty"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt.bak").write_text("x")
    with pytest.raises(DatasetError, match=r"stuff: no images found \(looked for .jpg"):
        detect_format(tmp_path / "stuff")  # not "cannot tell the format": there is nothing to read
    (tmp_path / "data.json").write_text("{}")
    with pytest.raises(DatasetError, match="cannot tell the dataset format; pass --format one of"):
        detect_format(tmp_path / "data.json")
