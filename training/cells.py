"""The frozen default descriptor's cell GeMs of a run's images, computed once and cached in the run folder
(`cells.npz`): what the pyramid head trains on, resumable when the extraction is interrupted."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.datasets import Dataset
from vpr.log import logger


def encoder_for(dataset: Dataset):
    """The untrained default model's encoder, in the colour mode an index of this database would use."""
    from vpr.index.models import grey_database
    from vpr.learned import LearnedEncoder
    from vpr.models import default_model

    enc = LearnedEncoder(default_model())
    enc.colour = enc.colour and not grey_database(dataset.database)
    return enc


def _cached_cells(path: Path, key: str, parts: int) -> list[np.ndarray] | None:
    """The cells a cache file holds for key, or None (no file, another key, or a damaged file: a
    truncated cache is computed again, with a warning, never a traceback)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            cells = [z[f"part{i}"] for i in range(parts)]
        if len({len(c) for c in cells}) > 1 or any(c.ndim != 3 for c in cells):
            raise ValueError("its parts disagree")
        return cells
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        logger.warning("%s: unreadable (%s); computing its cells again", path, str(exc).splitlines()[0][:120])
        return None


def cell_cache(paths: list[Path], enc, cache: Path) -> list[np.ndarray]:
    """Each part's cell GeMs of every image, [N, cells, C] per part, computed once per run (cache)."""
    from vpr.images import read_image

    key = hashlib.sha256(json.dumps([[str(p) for p in paths], enc.meta, enc.colour]).encode()).hexdigest()
    cached = _cached_cells(cache, key, len(enc.parts))
    if cached is not None:
        return cached
    partial = cache.with_name(f".{cache.name}.partial.npz")  # what an interrupted run had computed
    done: list[np.ndarray] = [np.zeros(0, np.float32)] * len(enc.parts)
    earlier = _cached_cells(partial, key, len(enc.parts))
    if earlier is not None:
        done = earlier
        logger.info("descriptor cells: %d of %d images from an interrupted run", len(done[0]), len(paths))
    start = len(done[0]) if done[0].ndim > 1 else 0
    fresh: list[list[np.ndarray]] = [[] for _ in enc.parts]
    bar = tqdm(total=len(paths), initial=start, desc="descriptor cells", unit="image")
    for n, path in enumerate(paths[start:], start + 1):
        for i, c in enumerate(enc.cells(read_image(path))):
            fresh[i].append(c.astype(np.float32))
        bar.update(1)
        if n % CELLS_SAVED_EVERY == 0 or n == len(paths):
            done = [
                np.concatenate([d, np.stack(f)]) if d.ndim > 1 else np.stack(f) for d, f in zip(done, fresh)
            ]
            fresh = [[] for _ in enc.parts]
            _save_cells(partial if n < len(paths) else cache, key, done)
    bar.close()
    partial.unlink(missing_ok=True)
    return done


CELLS_SAVED_EVERY = 256  # images: an interrupted extraction loses at most this many


def _save_cells(path: Path, key: str, parts: list[np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, key=np.array(key), **{f"part{i}": a for i, a in enumerate(parts)})
    tmp.replace(path)
