"""`vpr images` and `vpr versions`: manage an index from the command line (what the service does over
HTTP), list and prune its versions, export its descriptors."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..errors import VprError
from ..kinds import KINDS
from ..log import logger, visible
from .args import accept_missing_mark, accept_missing_mark_option, latitude, longitude, positive_int
from .commands import summary


def register(sub) -> None:
    p = sub.add_parser(
        "images",
        help=summary("images"),
        description="Change an index without a rebuild (durable, as over HTTP; refused while `vpr serve` "
        "owns the index), list its images, or export its global descriptors.",
    )
    isub = p.add_subparsers(dest="images_command", required=True, metavar="SUBCOMMAND")
    p = isub.add_parser(
        "add",
        help="add photos (positions from --lat/--lon or their EXIF GPS)",
        description="Add photos (files, or every image in a folder) to the index's live log, durable when "
        "it returns; `vpr compact` folds them into a version. Each needs a position (--lat/--lon, or its "
        "EXIF GPS) unless the index holds none (retrieval only). A photo whose bytes the index already "
        "holds is added again, with a warning.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("images", nargs="+", help="image files or folders of them")
    p.add_argument("--lat", type=latitude, help="latitude for every image given (default: EXIF GPS)")
    p.add_argument("--lon", type=longitude, help="longitude for every image given")
    accept_missing_mark_option(p)
    p.set_defaults(func=add)
    p = isub.add_parser(
        "rm",
        help="remove images by id",
        description="Remove images by id (`vpr images list` shows them); durable when it returns.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("ids", nargs="+", type=int, help="image ids")
    accept_missing_mark_option(p)
    p.set_defaults(func=remove)
    p = isub.add_parser(
        "list",
        help="id, name, position of every image",
        description="One line per live image of the index: #id, name, and its position when it has one.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("--limit", type=positive_int, help="the first N only")
    p.set_defaults(func=list_images)
    p = isub.add_parser(
        "export",
        help="the global descriptors as .npz (ids, vectors) or hloc's .h5",
        description="Write the index's global descriptors of one kind, for your own search or to stand in "
        "for hloc's retrieval step (its global-features HDF5).",
    )
    p.add_argument("index", help="index directory")
    p.add_argument(
        "--kind",
        default="learned",
        choices=KINDS.names(),
        help="which descriptor kind (default learned; netvlad is its old name)",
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
        help=summary("versions"),
        description="List every version of an index (the current one marked); --prune deletes old ones.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument(
        "--prune", type=int, metavar="KEEP", help="delete all but the current and KEEP newest others"
    )
    p.set_defaults(func=versions)


def add(args) -> None:
    from ..datasets.exif import list_images
    from ..index import Index, additions, writer_lock

    if (args.lat is None) != (args.lon is None):
        raise VprError("give both --lat and --lon, or neither (then the EXIF GPS is used)")
    paths = []
    for path in map(Path, args.images):
        if path.is_dir():
            found = list_images(path)
            if not found:
                raise VprError(f"{path}: a folder with no images in it; nothing was added")
            paths += found
        elif path.is_file():
            paths.append(path)
        else:
            raise VprError(f"{path}: no such file or folder; nothing was added")
    latlon = None if args.lat is None else (args.lat, args.lon)
    accept_missing_mark(args)
    with writer_lock(Path(args.index), "vpr images add"), Index.load(args.index) as index:
        held = _held_bytes(index, {p.stat().st_size for p in paths})
        for path in paths:
            data = path.read_bytes()
            same = held.get(hashlib.sha256(data).hexdigest())
            if same is not None:
                logger.warning(
                    "%s: the index already holds these bytes (id %d); adding them again", path, same
                )
            new = additions.prepare(index, data, str(path), path.name, latlon, hint="give --lat and --lon")
            image_id = index.add_prepared(new, data)
            held[hashlib.sha256(data).hexdigest()] = image_id
            print(f"added {path} as #{image_id}")


def _held_bytes(index, sizes: set[int]) -> dict[str, int]:
    """sha256 -> id of the live images whose files have one of these sizes (only those can be the same
    bytes, so only they are read)."""
    out = {}
    for row in index.live_rows():
        p = Path(row.get("path") or "")
        try:
            size = p.stat().st_size if row.get("path") else -1
        except OSError:
            continue
        if size in sizes:
            out[hashlib.sha256(p.read_bytes()).hexdigest()] = int(row["id"])
    return out


def remove(args) -> None:
    from ..index import Index, writer_lock

    accept_missing_mark(args)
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
        for n, row in enumerate(index.live_rows()):
            if args.limit is not None and n >= args.limit:
                break
            where = "" if row["lat"] is None else f"  {row['lat']:.6f}, {row['lon']:.6f}"
            print(f"#{row['id']:<7d} {visible(row['name'])}{where}")


def export(args) -> None:
    from ..index import Index

    kind = KINDS.aliases.get(args.kind, args.kind)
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
        raise VprError(
            "an .h5 export needs h5py: pip install h5py (or the hloc extra: pip install -e '.[hloc]')"
        ) from None
    resolved = [p.resolve() for p in paths]
    root = (
        Path(image_root).resolve()
        if image_root
        else Path(os.path.commonpath([str(p.parent) for p in resolved]))
    )
    outside = next((p for p in resolved if not p.is_relative_to(root)), None)
    if outside is not None:
        raise VprError(f"--image-root {image_root}: {outside} is not under it")
    tmp = out.with_name(out.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        for p, v in zip(resolved, vectors):
            f.create_group(p.relative_to(root).as_posix()).create_dataset(
                "global_descriptor", data=v.astype(np.float32)
            )
    os.replace(tmp, out)
    return root


def versions(args) -> None:
    from ..index import versions as store

    if args.prune is not None:
        if args.prune < 0:
            raise VprError("--prune KEEP must be 0 or more")
        from ..index import writer_lock

        # the writer's lock: a build, a compaction or a service may be publishing (or serving) a version
        with writer_lock(Path(args.index), "vpr versions --prune"):
            for name in store.prune(Path(args.index), args.prune):
                print(f"deleted {name}")
    for v in store.versions(Path(args.index)):
        mark = "*" if v["current"] else " "
        print(f"{mark} {v['version']}  {v['created']}  {v['images']} images  {v['bytes'] / 1e6:.1f} MB")
