"""`vpr images` and `vpr versions`: manage an index from the command line (what the service does over
HTTP), list and prune its versions, export its descriptors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import VprError
from ..log import logger, visible
from .args import latitude, longitude, positive_int


def register(sub) -> None:
    p = sub.add_parser(
        "images",
        help="add, remove, list the images of an index; export its descriptors",
        description="Change an index without a rebuild (durable, as over HTTP; refused while `vpr serve` "
        "owns the index), list its images, or export its global descriptors.",
    )
    isub = p.add_subparsers(dest="images_command", required=True, metavar="SUBCOMMAND")
    p = isub.add_parser("add", help="add photos (positions from --lat/--lon or their EXIF GPS)")
    p.add_argument("index", help="index directory")
    p.add_argument("images", nargs="+", help="image files")
    p.add_argument("--lat", type=latitude, help="latitude for every image given (default: EXIF GPS)")
    p.add_argument("--lon", type=longitude, help="longitude for every image given")
    p.set_defaults(func=add)
    p = isub.add_parser("rm", help="remove images by id")
    p.add_argument("index", help="index directory")
    p.add_argument("ids", nargs="+", type=int, help="image ids")
    p.set_defaults(func=remove)
    p = isub.add_parser("list", help="id, name, position of every image")
    p.add_argument("index", help="index directory")
    p.add_argument("--limit", type=positive_int, help="the first N only")
    p.set_defaults(func=list_images)
    p = isub.add_parser("export", help="the global descriptors as a .npz of ids and vectors")
    p.add_argument("index", help="index directory")
    p.add_argument(
        "--kind",
        default="learned",
        help="vlad or learned (default; netvlad is its old name)",
    )
    p.add_argument(
        "--out",
        required=True,
        help="output file: .npz (arrays ids [N], vectors [N, d]) or .h5 (hloc's global-features layout: a "
        "group per image name holding `global_descriptor`, for hloc's pairs_from_retrieval; needs h5py)",
    )
    p.add_argument(
        "--image-root",
        metavar="DIR",
        help=".h5: the folder image names are relative to (default: the deepest folder holding them all)",
    )
    p.set_defaults(func=export)
    p = sub.add_parser(
        "versions",
        help="list the versions of an index, or prune old ones",
        description="List every version of an index (the current one marked); --prune deletes old ones.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument(
        "--prune", type=int, metavar="KEEP", help="delete all but the current and KEEP newest others"
    )
    p.set_defaults(func=versions)


def add(args) -> None:
    from ..index import Index, additions, writer_lock

    if (args.lat is None) != (args.lon is None):
        raise VprError("give both --lat and --lon, or neither (then the EXIF GPS is used)")
    with writer_lock(Path(args.index), "vpr images add"), Index.load(args.index) as index:
        for path in map(Path, args.images):
            if not path.is_file():
                raise VprError(f"{path}: no such file; nothing after it was added")
            latlon = None if args.lat is None else (args.lat, args.lon)
            data = path.read_bytes()
            new = additions.prepare(index, data, str(path), path.name, latlon, hint="give --lat and --lon")
            image_id = index.add_prepared(new, data)
            print(f"added {path} as #{image_id}")


def remove(args) -> None:
    from ..index import Index, writer_lock

    with writer_lock(Path(args.index), "vpr images rm"), Index.load(args.index) as index:
        missing = [i for i in args.ids if index.get(i) is None]
        if missing:
            raise VprError(f"no image with id {', '.join(map(str, missing))}; nothing removed")
        for i in args.ids:
            index.remove(i)
            print(f"removed #{i}")


def list_images(args) -> None:
    from ..index import Index

    with Index.load(args.index) as index:
        for n, row in enumerate(r for r in index.all_rows() if index.get(r["id"]) is not None):
            if args.limit is not None and n >= args.limit:
                break
            where = "" if row["lat"] is None else f"  {row['lat']:.6f}, {row['lon']:.6f}"
            print(f"#{row['id']:<7d} {visible(row['name'])}{where}")


def export(args) -> None:
    from ..index import Index

    kind = {"netvlad": "learned"}.get(args.kind, args.kind)
    with Index.load(args.index) as index:
        if kind not in index.kinds:
            raise VprError(f"this index has no {kind!r} descriptors; it has {', '.join(index.kinds)}")
        live = np.nonzero(index.alive)[0]
        out = Path(args.out)
        if out.suffix not in (".npz", ".h5", ".hdf5") or not out.parent.is_dir():
            raise VprError(f"--out {out}: needs a .npz or .h5 file in a folder that exists")
        vectors = index.vectors(kind)[live]
        if out.suffix == ".npz":
            np.savez(out, ids=index.ids_of(live), vectors=vectors)
        else:
            paths = [Path(index.row(int(p))["path"]) for p in live]
            root = write_hloc_global(out, paths, vectors, args.image_root)
            logger.info("image names in %s are relative to %s (--image-root)", out, root)
        print(f"wrote {len(live)} {kind} descriptors ({vectors.shape[1]}-d) to {out}")


def write_hloc_global(out: Path, paths: list[Path], vectors: np.ndarray, image_root: str | None) -> Path:
    """hloc's global-features file: one group per image name (relative to the root) with its
    `global_descriptor`; returns the root."""
    import os

    try:
        import h5py
    except ImportError:
        raise VprError("an .h5 export needs h5py: pip install h5py (or the hloc extra: pip install -e '.[hloc]')") from None
    resolved = [p.resolve() for p in paths]
    root = Path(image_root).resolve() if image_root else Path(os.path.commonpath([str(p.parent) for p in resolved]))
    outside = next((p for p in resolved if not p.is_relative_to(root)), None)
    if outside is not None:
        raise VprError(f"--image-root {image_root}: {outside} is not under it")
    tmp = out.with_name(out.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        for p, v in zip(resolved, vectors):
            f.create_group(p.relative_to(root).as_posix()).create_dataset("global_descriptor", data=v.astype(np.float32))
    os.replace(tmp, out)
    return root


def versions(args) -> None:
    from ..index import versions as store

    if args.prune is not None:
        if args.prune < 0:
            raise VprError("--prune KEEP must be 0 or more")
        for name in store.prune(Path(args.index), args.prune):
            print(f"deleted {name}")
    for v in store.versions(Path(args.index)):
        mark = "*" if v["current"] else " "
        print(f"{mark} {v['version']}  {v['created']}  {v['images']} images  {v['bytes'] / 1e6:.1f} MB")
