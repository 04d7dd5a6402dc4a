"""`vpr sfm`: a folder of photos as a COLMAP sparse model (retrieval pairs, vpr's matches, pycolmap)."""

from __future__ import annotations

from pathlib import Path

from .args import positive_int
from .commands import summary


def register(sub) -> None:
    from ..config import PRESETS
    from ..sfm import DENSE, PAIRS, PRESET

    p = sub.add_parser(
        "sfm",
        help=summary("sfm"),
        description="Structure from motion with vpr's own steps: image pairs from the learned descriptor's "
        "retrieval, RootSIFT matches (mutual nearest neighbours + ratio test), then COLMAP's geometric "
        "verification and incremental mapping (pycolmap, an optional dependency). The model's keypoints are "
        "the index's, so `vpr index PHOTOS --out IDX --sfm MODEL` then `vpr query IDX photo.jpg --pose` "
        "answers camera poses. Camera intrinsics: one camera per photo, from EXIF or COLMAP's prior, refined.",
    )
    p.add_argument("photos", help="photos: a folder, a CSV manifest or any dataset layout vpr reads")
    p.add_argument(
        "--image-root",
        help="the folder the model names its photos from (default: the dataset's folder, or the manifest's); "
        "every photo must be under it",
    )
    p.add_argument(
        "--out", required=True, help="a new folder for the model (cameras.bin, images.bin, points3D.bin)"
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="build the model from an index preset's features, so every triangulated keypoint of an index of "
        f"that preset has its 3D point; default: denser ones ({PRESET} at {DENSE['resize_max']} px, "
        f"{DENSE['max_keypoints']:,} keypoints: more points, steadier models), for an index of {PRESET}, "
        "which finds its points where its keypoints coincide with the model's. `vpr index --sfm` picks "
        f"the preset the model is for ({PRESET} by default)",
    )
    p.add_argument(
        "--pairs", type=positive_int, default=PAIRS, help=f"retrieval pairs per photo (default: {PAIRS})"
    )
    p.add_argument(
        "--workers", type=positive_int, help="processes for feature extraction (default: all cores)"
    )
    p.set_defaults(func=run)


def run(args) -> None:
    from ..sfm import main

    root = Path(args.image_root) if args.image_root else None
    res = main(Path(args.photos), Path(args.out), args.preset, args.pairs, args.workers, image_root=root)
    print(
        f"model {res.model}: {res.registered} of {res.images} photos registered, {res.points} 3D points, "
        f"mean reprojection error {res.reprojection_px:.2f} px"
    )
