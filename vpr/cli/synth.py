"""`vpr synth`: render a synthetic geotagged city (database + query traverse)."""

from __future__ import annotations

from pathlib import Path

from ..datasets.synth import SynthConfig
from .args import bounded, latitude, longitude, positive_float, positive_int
from .commands import summary


def register(sub) -> None:
    d = SynthConfig()
    p = sub.add_parser(
        "synth",
        help=summary("synth"),
        description="Render a synthetic city in the benchmark @UTM@ naming, deterministic per seed.",
    )
    p.add_argument("out", help="output folder (a benchmark root)")
    p.add_argument(
        "--places", type=positive_int, default=d.places, help=f"places on the route (default {d.places})"
    )
    p.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    p.add_argument("--origin-lat", type=latitude, default=d.origin_lat, help="latitude of the route start")
    p.add_argument("--origin-lon", type=longitude, default=d.origin_lon, help="longitude of the route start")
    p.add_argument(
        "--spacing-m",
        type=positive_float,
        default=d.spacing_m,
        help=f"distance between places (default {d.spacing_m:g} m)",
    )
    p.add_argument(
        "--viewpoint", type=bounded(float, 0), default=d.viewpoint, help="scale of the query viewpoint change"
    )
    p.add_argument(
        "--appearance",
        type=bounded(float, 0),
        default=d.appearance,
        help="scale of the query appearance change",
    )
    p.add_argument(
        "--sfm",
        action="store_true",
        help="also write COLMAP models: OUT/sparse (the database's true poses and 3D points, for "
        "`vpr index --sfm`) and OUT/sparse_queries (the queries' true poses, to score `vpr query --pose`)",
    )
    p.add_argument("--workers", type=positive_int, help="processes (default: all cores)")
    p.set_defaults(func=run)


def run(args) -> None:
    from ..datasets.synth import main

    cfg = SynthConfig(
        places=args.places,
        seed=args.seed,
        origin_lat=args.origin_lat,
        origin_lon=args.origin_lon,
        spacing_m=args.spacing_m,
        viewpoint=args.viewpoint,
        appearance=args.appearance,
    )
    out = main(cfg, Path(args.out), args.workers, models=args.sfm)
    print(f"wrote {args.places} places x 2 traverses to {out}/images/test/{{database,queries}}")
