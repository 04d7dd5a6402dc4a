"""Helpers several test modules share (fixtures are in the conftest.py files)."""

from __future__ import annotations

import csv
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import ExifTags, Image

from vpr.index.record import ImageFeatures

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared(name: str) -> Path:
    """A folder of ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (only present next to the project checkout)")
    return path


def query_paths(city: Path) -> list[Path]:
    """The synthetic city's query images, in place order."""
    return sorted((city / "images" / "test" / "queries").glob("*.jpg"))


def query_bytes(city: Path, i: int) -> bytes:
    return query_paths(city)[i].read_bytes()


def jpg(path: Path, exif_gps=None, size=(32, 24)) -> Path:
    """A small JPEG, with EXIF GPS tags when given."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = Image.new("RGB", size, (120, 80, 40))
    exif = img.getexif()
    if exif_gps:
        exif.get_ifd(ExifTags.IFD.GPSInfo).update(exif_gps)
    img.save(path, exif=exif)
    return path


def png_file(w: int, h: int, raw: bytes, depth: int = 8, colour_type: int = 2, interlace: int = 0) -> bytes:
    """A PNG written by hand: its IHDR, one IDAT of raw (rows with their filter bytes) deflated, IEND."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour_type, 0, 0, interlace)
    idat = zlib.compress(raw, 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def png_header_bomb(w: int = 8000, h: int = 8000) -> bytes:
    """A small PNG whose header claims 64 Mpx: must be refused before decoding."""
    return png_file(w, h, b"\x00" * (w // 8 + 1) * 64, depth=1, colour_type=0)


def log_changes(index_dir, city, adds: int, removed) -> list[int]:
    """Log `adds` additions (named a0.jpg, a1.jpg, ...; one city query's features) and then the removals
    removed(added ids) -> ids; the added ids."""
    from vpr.datasets import load_dataset
    from vpr.images import read_image
    from vpr.index import Index
    from vpr.retrieval import Retriever

    img = read_image(load_dataset(city).queries[0].path)
    with Index.load(index_dir) as index:
        qf = Retriever(index).encode(img)[0]
        added = [add_features(index, qf, f"a{i}.jpg") for i in range(adds)]
        assert all(index.remove(i) for i in removed(added))
    return added


def add_features(index, qf, name: str = "new") -> int:
    """Add an image to a loaded index from its query features (what the service does after encoding)."""
    row = {"name": name, "lat": 55.8, "lon": 13.3, "path": ""}
    return index.add(row, ImageFeatures(qf.kpts, qf.desc, qf.descriptors, None, qf.words, qf.vlad))


def check_outputs(out: Path, num_queries: int) -> dict:
    """The report files of `vpr eval` are all there and consistent; the report."""
    report = json.loads((out / "results.json").read_text())
    assert report["num_queries"] == num_queries
    for name in ("results.md", "recall.png", "pr.png", "per_query.csv"):
        assert (out / name).stat().st_size > 100, name
    rows = list(csv.DictReader((out / "per_query.csv").open()))
    assert len(rows) == num_queries * len(report["results"])
    assert {r["stage"] for r in report["results"]} == {"exact", "ann", "rerank"}
    for r in report["results"]:
        assert set(r["recall"]) == {"1", "5", "10", "20"} and r["latency_ms"]["p50"] > 0
        assert 0 <= r["auc_pr"] <= 1 and 0 <= r["recall_at_100p"] <= 1
    return report


def same_up_to_ties(a, b, atol=1e-5):
    """Two (scores, ids) rankings agree: equal scores, and equal id sets within each run of tied scores
    (the last run may be cut differently by k)."""
    (sa, ia), (sb, ib) = a, b
    assert len(ia) == len(ib) and np.allclose(sa, sb, atol=atol), (a, b)
    start = 0
    for i in range(1, len(sa) + 1):
        if i == len(sa) or abs(sa[i] - sa[start]) > atol:
            if i < len(sa):
                assert set(ia[start:i].tolist()) == set(ib[start:i].tolist()), (a, b)
            start = i


def post_image(url: str, data: bytes, filename: str = "n.jpg", timeout: float = 60, **fields):
    """POST /v1/images to a live `vpr serve` at url: an addition at lat 55.8, lon 13.3 unless fields say
    otherwise (form fields: lat, lon, name, ...); the response."""
    import httpx

    form = {"lat": "55.8", "lon": "13.3", **fields}
    return httpx.post(url + "/v1/images", files={"image": (filename, data)}, data=form, timeout=timeout)


def assert_network_matches_torch(network: dict, shape: tuple[int, int], seed: int = 0) -> None:
    """A feature-maps card's exported ONNX maps equal torch's on a random [1, 3, H, W] input (the same
    weights and blocks; needs torch), to 1e-4, with the card's channels."""
    torch = pytest.importorskip("torch")
    from training.feature_maps import FeatureMaps
    from training.model import load_backbone
    from vpr.models import network_model
    from vpr.runtime import onnx_session

    x = np.random.default_rng(seed).standard_normal((1, 3, *shape)).astype(np.float32)
    net = FeatureMaps(load_backbone(True, network["net"]), [pt["block"] for pt in network["parts"]]).eval()
    with torch.no_grad():
        want = [t.numpy() for t in net(torch.from_numpy(x))]
    got = onnx_session(network_model(network), 1, "missing").run(None, {"image": x})
    assert [g.shape[1] for g in got] == [pt["channels"] for pt in network["parts"]]
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-4, rtol=1e-4)
