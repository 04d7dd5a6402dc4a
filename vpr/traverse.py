"""One time-ordered traverse with its features, for loop closures (vpr.loops): the frames of a folder (any
dataset layout vpr reads; ordered as sequence matching orders them, vpr.sequence.traverse_order) or a
video's, described by the indexer's own extraction (vpr.index.extract), cached for resume."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError
from .log import logger


@dataclass
class Traverse:
    images: list  # GeoImage, in traverse order
    names: list[str]
    learned: np.ndarray  # [N, D] unit vectors
    features: list  # ImageFeatures
    order: str  # how the frames were ordered
    video: bool
    times: np.ndarray | None  # seconds, when every frame has a time

    def __len__(self) -> int:
        return len(self.images)

    def window_limits(self, window: int, window_s: float | None) -> np.ndarray:
        from .loops import window_limits

        if window_s is not None and self.times is None:
            raise ConfigError(
                "--window-s needs a time for every frame (a video's, or timestamps in the dataset); "
                "use --window (frames)"
            )
        return window_limits(len(self), window, self.times, window_s)


def seconds(stamp) -> float | None:
    """A timestamp as seconds: a number, an ISO date-time, or EXIF's `YYYY:MM:DD HH:MM:SS`; else None."""
    if stamp in (None, ""):
        return None
    text = str(stamp).strip()
    try:
        return float(text)
    except ValueError:
        pass
    if len(text) >= 19 and text[4] == ":" and text[7] == ":":  # EXIF writes the date with colons
        text = text[:4] + "-" + text[5:7] + "-" + text[8:]
    try:
        t = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return (t if t.tzinfo else t.replace(tzinfo=dt.UTC)).timestamp()


def load_traverse(
    source: Path, work: Path, stride: int = 1, xfeat: bool = True, workers=None, model: Path | None = None
) -> Traverse:
    """The frames of source (a folder or a video; a video keeps every stride-th frame) with their learned
    descriptor (model's: an ONNX file, a trained one; default vpr's) and local features (XFeat's too with
    xfeat), extracted into work/ (reused on a rerun)."""
    from .datasets import load_dataset
    from .images import is_video
    from .sequence import traverse_order

    source = Path(source)
    video = is_video(source)
    if video:
        images, times = _video_frames(source, work / "frames", stride)
        order = "video frame order"
    else:
        ds = load_dataset(source)
        found = list(dict.fromkeys([*ds.database, *ds.queries]))  # a split layout: both roles, once
        perm, order = traverse_order(found)
        images = [found[i] for i in perm]
        stamps = [seconds(im.timestamp) for im in images]
        times = np.array(stamps, float) if all(s is not None for s in stamps) else None
        if times is not None and np.any(np.diff(times) < 0):
            times = None  # several sub-folders: each restarts its clock, so no one time axis
    if len(images) < 2:
        raise ConfigError(f"{source}: a traverse needs at least 2 frames, found {len(images)}")
    learned, features, keep = describe_images(images, work, xfeat, workers, model=model)
    if len(keep) < len(images):
        logger.warning("%d frames could not be read and are left out", len(images) - len(keep))
        images = [images[i] for i in keep]
        times = None if times is None else times[keep]
    names = [f"{im.path.parent.name}/{im.path.name}" if not video else im.path.stem for im in images]
    return Traverse(images, names, learned, features, order, video, times)


def _video_frames(path: Path, folder: Path, stride: int):
    """(GeoImages of every stride-th frame, written once as PNGs into folder; their times in seconds)."""
    import cv2

    from .datasets import make_image
    from .images import video_frames

    folder.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    cap.release()
    done = folder / f"complete-stride{stride}"
    if not done.is_file():
        for name, frame in video_frames(path, stride):
            cv2.imwrite(str(folder / f"{int(name.rsplit('#', 1)[1]):07d}.png"), frame)
        done.touch()
    paths = sorted(folder.glob("*.png"))
    numbers = np.array([int(p.stem) for p in paths], float)
    images = [make_image(p) for p in paths]
    return images, (numbers / fps if fps > 0 else None)


def describe_images(images, work: Path, xfeat: bool, workers, features: dict | None = None, model=None):
    """(learned [M, D], ImageFeatures [M], positions of the M readable images) by the indexer's
    extraction with the default configuration, its features section overridden by features (`vpr sfm`
    too, so its keypoints are an index's) and the learned descriptor model's (an ONNX file; None: the
    default)."""
    from . import config
    from .index.extract import extract_features, work_dir, work_key
    from .index.models import global_models, xfeat_options
    from .index.record import ImageFeatures
    from .parallel import make_engine

    conf = config.resolve("default", {"xfeat": {"enabled": bool(xfeat)}, "features": features or {}})
    models, conf, _ = global_models(conf, model, images)
    opts = xfeat_options(conf, models)
    paths = [im.path for im in images]
    cache = work_dir(work, paths, work_key(conf, models))
    engine = make_engine("local", workers)
    try:
        feats = extract_features(paths, conf["features"], cache, engine, models, opts)
    finally:
        engine.close()
    keep = [i for i, f in enumerate(feats) if isinstance(f, ImageFeatures)]
    features = [feats[i] for i in keep]
    learned = np.stack([f.learned for f in features]) if features else np.zeros((0, 1), np.float32)
    return learned, features, keep
