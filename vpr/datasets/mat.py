"""Pittsburgh (pitts30k/250k) and Tokyo 24/7 `dbStruct` .mat files (NetVLAD's format; UTM arrays 2xN)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

from ..errors import DatasetError
from .base import Dataset, make_image

# The .mat files store UTM without a zone; these are the zones of the public sets.
KNOWN_ZONES = {"pitts": "17T", "tokyo": "54S"}
REQUIRED = ("dbImage", "utmDb", "qImage", "utmQ")


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() == ".mat"


def _strings(value, field: str, path: Path) -> list[str]:
    arr = np.atleast_1d(np.asarray(value, dtype=object)).ravel()
    try:
        return [str(np.asarray(v).item() if np.asarray(v).size == 1 else v).strip() for v in arr]
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: field {field!r} is not a list of image names") from None


def _utm(value, count: int, field: str, path: Path) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.size == 2 and count == 1:
        arr = arr.reshape(2, 1)
    if arr.ndim != 2 or 2 not in arr.shape:
        raise DatasetError(f"{path}: field {field!r} has shape {arr.shape}, expected 2xN")
    arr = arr if arr.shape[0] == 2 else arr.T
    if arr.shape[1] != count:
        raise DatasetError(f"{path}: field {field!r} has {arr.shape[1]} positions for {count} images")
    return arr.T


def _zone(path: Path, which: str, utm_zone: str | None) -> str | None:
    if utm_zone:
        return utm_zone
    key = (which + path.name).lower()
    return next((z for prefix, z in KNOWN_ZONES.items() if prefix in key), None)


def read(
    path: Path,
    images_root: str | Path | None = None,
    queries_root: str | Path | None = None,
    utm_zone: str | None = None,
    **_,
) -> Dataset:
    """Read a dbStruct; database paths are relative to images_root (default: the .mat's folder)."""
    try:
        mat = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except Exception as exc:  # noqa: BLE001 - scipy raises many types (ValueError, TypeError, MatReadError) on bad files
        raise DatasetError(f"{path}: not a readable MATLAB file ({type(exc).__name__}: {exc})") from None
    if "dbStruct" not in mat:
        raise DatasetError(
            f"{path}: no 'dbStruct' variable (found: {sorted(k for k in mat if not k.startswith('__'))})"
        )
    s = mat["dbStruct"]
    missing = [f for f in REQUIRED if not hasattr(s, f)]
    if missing:
        raise DatasetError(f"{path}: dbStruct lacks fields {missing}")
    which = str(getattr(s, "whichSet", ""))
    db_names, q_names = _strings(s.dbImage, "dbImage", path), _strings(s.qImage, "qImage", path)
    utm_db, utm_q = _utm(s.utmDb, len(db_names), "utmDb", path), _utm(s.utmQ, len(q_names), "utmQ", path)
    root = Path(images_root) if images_root else path.parent
    q_root = (
        Path(queries_root)
        if queries_root
        else (root / "queries_real" if (root / "queries_real").is_dir() else root)
    )
    zone = _zone(path, which, utm_zone)

    def records(names, utm, base):
        return [
            make_image(base / n, easting=float(e), northing=float(nn), zone=zone)
            for n, (e, nn) in zip(names, utm)
        ]

    return Dataset(
        f"{path.stem}" + (f" ({which})" if which else ""),
        "mat",
        root,
        records(db_names, utm_db, root),
        records(q_names, utm_q, q_root),
    )
