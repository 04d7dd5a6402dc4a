"""`vpr sfm`: a folder of photos as a COLMAP sparse model (retrieval pairs, vpr's matches, pycolmap)."""

from __future__ import annotations

from pathlib import Path

from .args import positive_int
from .commands import summary


def register(sub) -> None:
    from ..config import PRESETS
    from ..sfm import ATTEMPTS, AUTO_GPS, DENSE, MAPPER, MAPPERS, PAIRS, PRESET, WHOLE

    p = sub.add_parser(
        "sfm",
        help=summary("sfm"),
        description="Structure from motion with vpr's own steps: image pairs from the learned descriptor's "
        "retrieval, RootSIFT matches (mutual nearest neighbours + ratio test), then COLMAP's geometric "
        "verification and mapping (pycolmap, an optional dependency: GLOMAP's global mapper for geotagged photos, "
        "the incremental one otherwise). The model's keypoints are "
        "the index's, so `vpr index PHOTOS --out IDX --sfm MODEL` then `vpr query IDX photo.jpg --pose` "
        "answers camera poses. Camera intrinsics: one camera per camera body, focal length and size that the "
        "photos' EXIF names (one per photo without EXIF), its EXIF focal length the prior (refined). "
        "Geotagged photos: the model is aligned onto their GPS (metres east, north and up of the first one's UTM "
        "position; vpr.json says the frame). Every model is checked against its photos (camera centres that "
        "collapse, GPS that disagrees after alignment, focal lengths far from EXIF) and each disagreement is "
        "reported instead of a healthy model.",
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
    p.add_argument(
        "--mapper",
        choices=MAPPERS,
        default=MAPPER,
        help="COLMAP's global mapper (GLOMAP: rotations, then positions, of all photos at once; steady on a "
        "forward walk), its incremental one (a photo at a time from an initial pair), or auto: global when "
        f"{AUTO_GPS} or more photos are geotagged (their GPS then checks the model), else incremental "
        f"(default: {MAPPER})",
    )
    p.add_argument(
        "--attempts",
        type=positive_int,
        default=ATTEMPTS,
        help="COLMAP mapping runs at most, each with another seed, until one is healthy and holds "
        f"{round(WHOLE * 100)}%% of the photos; the best is kept (default: {ATTEMPTS})",
    )
    p.set_defaults(func=run)


def run(args) -> None:
    from ..sfm import main

    root = Path(args.image_root) if args.image_root else None
    res = main(
        Path(args.photos),
        Path(args.out),
        args.preset,
        args.pairs,
        args.workers,
        image_root=root,
        attempts=args.attempts,
        mapper=args.mapper,
    )
    print(
        f"model {res.model}: {res.registered} of {res.images} photos registered, {res.points} 3D points, "
        f"mean reprojection error {res.reprojection_px:.2f} px"
    )
    h = res.health
    if res.geo is not None and h.gps_error_m is not None:
        e = h.gps_error_m
        print(
            f"geo-registered on {res.geo['aligned_photos']} photos' GPS (metres east/north of UTM "
            f"{res.geo['zone']} {res.geo['origin'][0]:.1f} E {res.geo['origin'][1]:.1f} N): camera centres "
            f"{e['median']:.1f} m from their GPS at the median, {e['max']:.1f} m at worst"
        )
    if h.focal_ratio is not None:
        print(f"focal lengths {h.focal_ratio['min']:.2f}-{h.focal_ratio['max']:.2f}x their EXIF ones")
    for note in h.notes:
        print(f"note: {note}")
    if h.ok:
        print("checked against the photos: no disagreement found")
    else:
        print(f"the model disagrees with its photos in {len(h.problems)} way(s), do not trust it as it is:")
        for problem in h.problems:
            print(f"  - {problem}")
