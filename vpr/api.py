"""The Python API: what scripts and notebooks use, over the same pipeline as the CLI and the service.

    import vpr

    vpr.build("photos/", "photos.idx")                   # a dataset folder or file, or a vpr.Dataset
    with vpr.open("photos.idx") as index:
        result = index.query("query.jpg", top_k=5)       # a path, encoded bytes or a decoded image
        best = result.matches[0]                         # .id .name .lat .lon .score .inliers
        if result.estimate:                              # .lat .lon .uncertainty_m .confidence
            ...
    report = vpr.evaluation("photos.idx", "queries/")      # recall@N per method and stage

The public names are `vpr.__all__`; everything else may change between versions.
"""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Self

import numpy as np

from . import config
from .datasets import Dataset, load_dataset
from .errors import VprError
from .evaluation import EvalOptions
from .evaluation import main as _evaluate
from .images import decode_image, read_image
from .index import Index as _LoadedIndex
from .index import additions, store, writer_lock
from .index import build as _build
from .rerank import Estimate, Match  # noqa: F401 - the types of an answer, re-exported by vpr.__all__
from .retrieval import SHORTLIST, TOP_K, QueryResult, Retriever
from .serialize import result_to_dict
from .shortlist import supported_methods

Result = QueryResult
ImageInput = str | Path | bytes | np.ndarray
Prior = tuple[float, float, float]  # lat, lon, radius in metres


def read_dataset(path: str | Path, format: str | None = None, **options) -> Dataset:
    """A geotagged image set (EXIF folder, CSV manifest, benchmark layout, .mat, MSLS, place-labelled
    folders; detected unless format says), with its database and query images."""
    return load_dataset(path, format, **options)


def build(
    dataset: str | Path | Dataset,
    out: str | Path,
    *,
    preset: str = "default",
    options: dict | None = None,
    model: str | Path | None = None,
    workers: int | None = None,
    force: bool = False,
) -> Path:
    """Index a dataset's database images into a new version of the index at out (what `vpr index` does);
    returns the version's folder. options: configuration overrides, as `vpr index --set` takes them;
    model: a learned descriptor trained with `vpr train` + `vpr export` instead of the default one."""
    ds = dataset if isinstance(dataset, Dataset) else read_dataset(dataset)
    conf = config.resolve(preset, options)
    return _build.main(
        conf, ds, Path(out), workers=workers, model=Path(model) if model else None, force=force, preset=preset
    )


def open(path: str | Path, options: dict | None = None) -> Index:
    """The index at path, loaded and verified; options: query options for every query (vpr.options)."""
    return Index(path, options)


def evaluate(
    index: str | Path | Index, queries: str | Path | Dataset, out: str | Path | None = None, **options
) -> dict:
    """Recall@N, PR and latency of a query set against an index (what `vpr eval` does); options: the
    fields of vpr.evaluation.EvalOptions (methods, recall_values, radius_m, shortlist, rerank, limit,
    query, allow_overlap, sequence). The report files go to out (none kept without it); returns the
    report (results.json)."""
    path = index.path if isinstance(index, Index) else Path(index)
    ds = queries if isinstance(queries, Dataset) else read_dataset(queries)
    opts = EvalOptions(**options)
    if out is not None:
        return _evaluate(path, ds, Path(out), opts)
    with tempfile.TemporaryDirectory(prefix="vpr-eval-") as tmp:
        return _evaluate(path, ds, Path(tmp) / "eval", opts)


class Index:
    """A loaded index: queries, and changes to its live log (held under its writer lock while the
    Index is open for writing, as `vpr images add` does). Close it, or use it as a context manager."""

    def __init__(self, path: str | Path, options: dict | None = None):
        self.path, self._options = Path(path), options
        self._index = _LoadedIndex.load(self.path)
        self._retriever = Retriever(self._index, options)
        self._log_bytes = self._log_size()  # what of the log this Index has replayed

    # --- what it holds ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._index)

    @property
    def version(self) -> str:
        return self._index.version

    @property
    def methods(self) -> tuple[str, ...]:
        """The retrieval methods this index answers (learned and fused need its learned descriptor)."""
        return supported_methods(self._index)

    def images(self) -> list[dict]:
        """Every live image: id, name, lat, lon (None when unknown), path."""
        keys = ("id", "name", "lat", "lon", "path")
        return [{k: r.get(k) for k in keys} for r in self._index.live_rows()]

    def get(self, image_id: int) -> dict | None:
        return self._index.get(image_id)

    # --- queries ---------------------------------------------------------------------------------
    def query(
        self,
        image: ImageInput,
        top_k: int = TOP_K,
        method: str | None = None,
        prior: Prior | None = None,
        shortlist: int = SHORTLIST,
        rerank: bool = True,
        options: dict | None = None,
        pose: bool = False,
    ) -> Result:
        """The matching database images of a photo (a path, encoded bytes, or a decoded BGR/grey uint8
        array) and its estimated position: a Result with matches (Match: id, name, lat, lon, score,
        inliers, xfeat_inliers), estimate (Estimate or None with abstain_reason) and timings_ms. method:
        bovw, vlad, learned or fused (default); prior: (lat, lon, radius_m) to search near. pose: the
        camera's pose too (an index built with --sfm): result.pose (R, t, centre, inliers, camera) or
        None with result.pose_reason; a path's or bytes' EXIF focal length is used when there is one."""
        img = _image(image)
        exif = None
        if pose and not isinstance(image, np.ndarray):
            exif = image if isinstance(image, bytes) else Path(image).read_bytes()
        with self._index.lock.read():  # the index it reads is not swapped (a reload) under it
            return self._retriever.query(
                img,
                method or "fused",
                top_k,
                shortlist,
                rerank,
                prior=prior,
                options=options,
                pose=pose,
                exif=exif,
            )

    def to_dict(self, result: Result) -> dict:
        """A result as the JSON `vpr query --json` and the service answer."""
        return result_to_dict(result, self._index)

    # --- changes ---------------------------------------------------------------------------------
    def add(
        self,
        image: str | Path | bytes,
        lat: float | None = None,
        lon: float | None = None,
        name: str | None = None,
        heading: float | None = None,
    ) -> int:
        """Add a photo (a path or its encoded bytes) at lat/lon, or its EXIF GPS; its id. Durable when it
        returns (the live log); `vpr compact` folds additions into a new version."""
        if (lat is None) != (lon is None):
            raise VprError("give both lat and lon, or neither (then the EXIF GPS is used)")
        if not isinstance(image, bytes) and not Path(image).is_file():
            raise VprError(f"{image}: no such file")
        data, source = (
            (image, name or "image") if isinstance(image, bytes) else (Path(image).read_bytes(), str(image))
        )
        name = name or Path(source).name
        latlon = None if lat is None else (lat, lon)
        with self._writing():
            new = additions.prepare(self._index, data, source, name, latlon, heading, hint="give lat and lon")
            return self._index.add_prepared(new, data)

    def remove(self, image_id: int) -> bool:
        """Remove an image; False when the index has no such live image."""
        with self._writing():
            return self._index.remove(int(image_id))

    @contextmanager
    def _writing(self):
        """The index's writer lock, with this Index brought up to date first if another writer changed
        the index since it was loaded (a new version, or log lines it has not replayed)."""
        with writer_lock(self.path, "the vpr Python API"):
            # another writer appended to the log (its size moved) or published a version; reading the
            # log's size, not the log, keeps a script's thousand additions linear
            if store.current_version(self.path) != self._index.dir or self._log_size() != self._log_bytes:
                self._reload()
            try:
                yield
            finally:
                self._log_bytes = self._log_size()

    def _log_size(self) -> int:
        path = self._index.log.path
        return path.stat().st_size if path.is_file() else 0

    def _reload(self) -> None:
        old = self._index
        with old.lock.write():  # queries in flight on the old version end first; later ones read the new
            self._index = _LoadedIndex.load(self.path, lock=old.lock)
            self._retriever = Retriever(self._index, self._options)
            old.close()

    # --- lifetime --------------------------------------------------------------------------------
    def close(self) -> None:
        self._index.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"vpr.Index({str(self.path)!r}, version {self.version}, {len(self)} images)"


def _image(image: ImageInput) -> np.ndarray:
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise VprError(f"expected a uint8 image [H, W] or [H, W, 3], got {image.dtype} {image.shape}")
        return image
    if isinstance(image, bytes):
        return decode_image(image, "image")
    return read_image(Path(image))
