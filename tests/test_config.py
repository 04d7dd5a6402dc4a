"""vpr.config: configurations of older indexes."""

import json
import shutil

from vpr.index import Index
from vpr.index.store import current_version


def test_index_from_before_the_recorded_sift_options_queries_as_built(city_index, tmp_path):
    copy = tmp_path / "old"
    shutil.copytree(city_index, copy)
    path = current_version(copy) / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["config"]["features"] = {"name": "rootsift", "resize_max": 640, "max_keypoints": 2000}
    path.write_text(json.dumps(manifest))
    extractor = Index.load(copy).extractor
    assert (extractor.conf.first_octave, extractor.conf.contrast_threshold) == (-1, 0.02)
    assert Index.load(city_index).extractor.conf.first_octave == 0
