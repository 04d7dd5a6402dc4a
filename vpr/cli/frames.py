"""`vpr query INDEX FRAMES --sequence L`: a folder of ordered frames or a video, matched as a sequence
(vpr.sequence), answered frame by frame."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import ConfigError, VprError
from ..images import is_video, video_frames
from ..log import logger


def folder_frames(folder: Path, stride: int = 1) -> Iterator[tuple[str, np.ndarray | None, str]]:
    """(name, BGR image or None when unreadable, traverse) of a folder's images in traverse order
    (vpr.sequence.traverse_order: each subfolder a traverse, frames by frame number, else name)."""
    from ..datasets import GeoImage
    from ..datasets.exif import list_images
    from ..images import read_image
    from ..sequence import traverse_order

    paths = list_images(folder)
    if not paths:
        raise VprError(f"{folder}: no images found in the folder")
    order, how = traverse_order([GeoImage(p) for p in paths])
    logger.info("%d frames in %s, ordered by %s", len(paths), folder, how)
    for i in order.tolist()[::stride]:
        path = paths[i]
        try:
            img = read_image(path)
        except VprError as exc:
            logger.warning("skipped %s", exc)
            img = None
        yield path.relative_to(folder).as_posix(), img, path.parent.as_posix()


def check_args(args) -> None:
    """Options that mean nothing for a sequence are refused, not ignored."""
    if args.show:
        raise ConfigError("--show draws one query: not with a sequence")
    if args.pairs:
        raise ConfigError("--pairs pairs query images with database images: not with a sequence")
    if args.lat is not None:
        raise ConfigError("a position prior (--lat/--lon) is not used when matching a sequence")


def answer_sequence(args, index, retriever, source: Path) -> list[tuple[str, dict]]:
    """(frame name, answer) per frame, printed as they come (one JSON object per line with --json)."""
    from ..sequence import SequenceMatcher, answer_frame
    from ..shortlist import method_name

    method = method_name(args.method)
    kind = method if method in index.kinds else None
    stream = SequenceMatcher.for_index(index, kind, {"length": args.sequence or 10}).stream()
    if is_video(source):
        frames = ((name, img, "video") for name, img in video_frames(source, args.stride))
    else:
        frames = folder_frames(source, args.stride)
    logger.info("matching %s as a sequence of %d frames on %s", source, stream.length, stream.matcher.kind)
    answers, traverse = [], None
    for name, img, trav in frames:  # the per-frame lines are the progress
        if img is None:
            continue
        if trav != traverse:  # a new subfolder is a new traverse: no frames before
            stream.reset()
            traverse = trav
        out = answer_frame(retriever, stream, img, args.top_k)
        answers.append((name, out))
        if args.json:
            print(json.dumps({"query": name, **out}))
        else:
            best = out["matches"][0] if out["matches"] else None
            what = f"#{best['id']} {best['name']} score {best['score']:.2f}" if best else "no match"
            print(f"{name}: {what} ({out['sequence_frames']} frames)", flush=True)
    return answers
