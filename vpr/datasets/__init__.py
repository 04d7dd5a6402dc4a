"""Readers for geotagged image databases, looked up by name or detected from the path."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from ..errors import DatasetError
from ..log import logger
from ..registry import Registry
from . import benchmark, csv_manifest, exif, mat, msls, paired
from .base import DEFAULT_RADIUS_M, IMAGE_EXTENSIONS, Dataset, GeoImage, ground_truth, make_image
from .exif import is_index_folder, list_images

# Detection order matters: the specific layouts first, a plain folder of EXIF photos last.
READERS: Registry[ModuleType] = Registry(
    "dataset format",
    {"mat": mat, "csv": csv_manifest, "msls": msls, "benchmark": benchmark, "places": paired, "exif": exif},
    aliases={"utm-names": "benchmark"},  # the file naming the benchmark format reads
)
FORMATS = READERS.names()


def detect_format(path: Path) -> str:
    """The name of the first reader that recognises path."""
    for name, reader in READERS.items():
        if reader.detect(path):
            return name
    if path.is_dir() and not list_images(path):
        raise DatasetError(
            f"{path}: no images found (looked for {', '.join(IMAGE_EXTENSIONS)}, in sub-folders too)"
        )
    raise DatasetError(
        f"{path}: cannot tell the dataset format; pass --format one of {{{','.join(FORMATS)}}}"
    )


def load_dataset(path: str | Path, format: str | None = None, **options) -> Dataset:
    """Read a dataset with the named reader, or the detected one; options go to the reader."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    if path.is_dir() and not any(path.iterdir()):
        raise DatasetError(f"{path}: the folder is empty")
    if path.is_dir() and is_index_folder(path):
        raise DatasetError(
            f"{path}: this is a vpr index, not a dataset (`vpr images list {path}` shows its images, "
            f"`vpr images export` writes them out)"
        )
    if path.is_dir() and format is None and (path / "manifest.csv").is_file():
        logger.info(
            "%s holds a manifest.csv: reading it (--format exif reads the folder's EXIF instead)", path
        )
        path = path / "manifest.csv"
    name = format or detect_format(path)
    reader = READERS.get(name)
    dataset = reader.read(path, **{k: v for k, v in options.items() if v is not None})
    logger.info("loaded %r from %s (format %s)", dataset, path, name)
    return dataset


__all__ = [
    "DEFAULT_RADIUS_M",
    "FORMATS",
    "Dataset",
    "GeoImage",
    "detect_format",
    "ground_truth",
    "load_dataset",
    "make_image",
]
