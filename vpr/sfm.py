"""`vpr sfm`: a folder of photos becomes a COLMAP sparse model with vpr's own steps, hloc's recipe: image
pairs from the learned descriptor's retrieval, tentative matches of the indexer's RootSIFT features (mutual
nearest neighbours + ratio test, vpr.verify), COLMAP's two-view geometric verification and its global
(GLOMAP) or incremental mapping (pycolmap), on a database of one camera per EXIF camera (vpr.sfm_db). The
model's keypoints are vpr's, so `vpr index --sfm` finds a 3D point for every triangulated one of them
(vpr.index.scene)."""

from __future__ import annotations

import json
import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import config
from .colmap import require_pycolmap
from .errors import ConfigError, DatasetError
from .log import logger
from .sfm_check import Health
from .sfm_db import quiet_glog, write_database
from .sfm_geo import geo_register, gps_enu, model_health
from .verify import default_conf as verify_default
from .verify import match_mnn_ratio

PAIRS = 20  # retrieval pairs per image (all pairs below this many images)
# the index preset a model is for: the default registered 2 of the 10 Sacre Coeur photos (30-70 matches a
# pair), `accurate` all 10 with ~600 points
PRESET = "accurate"
# what the mapper sees without --preset: `accurate` at 1024 px with 8,000 keypoints (~1,700 points for
# the 10 photos; a model of nine of them is whole 10 times of 10, against 7-8 with `accurate`); an index
# of `accurate` finds its points where its keypoints coincide with the model's
DENSE = {"resize_max": 1024, "max_keypoints": 8000}
ABOUT = "vpr.json"
# how COLMAP maps the verified pairs: `global` (GLOMAP: rotation averaging, then global positioning and
# bundle adjustment) or `incremental` (one photo at a time from an initial pair); `auto` picks global for
# geotagged photos (AUTO_GPS of them or more) and incremental otherwise. Measured (bench.run sfm, 5
# seeds): on Lund's forward walk (29 photos, 180 m) the incremental mapper's models put a stretch 145-160
# m off GPS for every seed, the global one gives the walk for every seed (3.4 m from GPS at the median);
# on Sacre Coeur's tourist photos (no GPS, nothing to check a model's shape against) both register all
# 10, but models of nine of them (bench.run pose) came out wrong by 12 and 133 degrees for 2 of 10 with
# the global mapper (nothing without GPS tells), whole and right for 10 of 10 with the incremental one
MAPPERS = ("auto", "global", "incremental")
MAPPER = "auto"
AUTO_GPS = 3
# the initial pair's least triangulation angle for the incremental mapper (degrees; COLMAP's default
# 16): a walk down a street moves forward, its neighbours see the facades at small angles
INIT_MIN_TRI_ANGLE = 6.0
# the inliers a pair's two-view geometry needs to count (COLMAP's default 15): on Lund, pairs 100-180 m
# apart verify with 16-30 chance inliers, and they put a photo 160 m from its place in the global model
MIN_INLIERS = 30
ATTEMPTS = 5  # mapping runs (seeds) at most, until one is healthy and WHOLE
WHOLE = 0.9  # of the photos registered


@dataclass
class SfmResult:
    model: Path
    images: int
    registered: int
    points: int
    pairs: int
    reprojection_px: float
    health: Health | None = None  # the model against its photos (vpr.sfm_check)
    geo: dict | None = None  # the frame a geo-registered model is in (metres east/north/up of an origin)
    attempts: list | None = None  # each mapping attempt: seed, registered, points, ok, GPS error, focal


def retrieval_pairs(learned: np.ndarray, k: int) -> list[tuple[int, int]]:
    """Each image with its k most similar others by the learned descriptor, each pair once (i < j)."""
    n = len(learned)
    if n < 2:
        return []
    sims = learned @ learned.T
    np.fill_diagonal(sims, -np.inf)
    k = min(k, n - 1)
    best = np.argsort(-sims, axis=1)[:, :k]
    return sorted({(min(i, int(j)), max(i, int(j))) for i in range(n) for j in best[i]})


def model_preset(model: Path) -> str | None:
    """The index preset a model of `vpr sfm` is for (None: another tool's model)."""
    from .index.scene import model_about

    return model_about(Path(model)).get("preset")


def main(
    source: Path,
    out: Path,
    preset: str | None = None,
    pairs_per_image: int = PAIRS,
    workers=None,
    min_matches: int = 15,
    image_root: Path | None = None,
    attempts: int = ATTEMPTS,
    mapper: str = MAPPER,
    every: bool = False,
) -> SfmResult:
    """The model of source's photos in out (COLMAP binary: cameras.bin, images.bin, points3D.bin; the
    matching database in out/database.db; what vpr built it with in out/vpr.json), from the features of
    an index preset (its keypoints are then exactly an index's), or by default denser ones (DENSE over
    PRESET, which an index of PRESET is recorded to use); the largest model when the photos fall into
    several. mapper: one of MAPPERS; every: run all the attempts (the benchmark's repeatability)."""
    pycolmap = require_pycolmap("vpr sfm")
    source, out = Path(source), Path(out)
    if mapper not in MAPPERS:
        raise ConfigError(f"mapper must be one of {{{','.join(MAPPERS)}}}, not {mapper!r}")
    images, names, root = _photos(source, image_root)
    if mapper == "auto":
        geotagged = sum(im.lat is not None and im.lon is not None for im in images)
        mapper = "global" if geotagged >= AUTO_GPS else "incremental"
        logger.info("mapper: %s (%d of the %d photos are geotagged)", mapper, geotagged, len(images))
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out} exists and is not empty: choose a new folder for the model")
    with _left_as_found(out):
        from .parallel import threads
        from .traverse import describe_images

        features = config.resolve(preset or PRESET, {} if preset else {"features": DENSE})["features"]
        learned, feats, keep = describe_images(images, out / "work", False, workers, features)
        if len(keep) < len(images):
            logger.warning("%d photos could not be read and are left out", len(images) - len(keep))
        names = [names[i] for i in keep]
        paths = [images[i].path for i in keep]
        pairs = retrieval_pairs(learned, pairs_per_image)
        logger.info(
            "%d photos, %d pairs from the learned descriptor's retrieval (%d per photo)",
            len(names),
            len(pairs),
            pairs_per_image,
        )
        ratio = verify_default["ratio"]
        max_side = features["resize_max"]

        def match(pair):
            i, j = pair
            return match_mnn_ratio(feats[i].desc, feats[j].desc, ratio)

        matches = list(tqdm(threads().map(match, pairs), total=len(pairs), desc="match", unit="pair"))
        db_path = out / "database.db"
        pairs_file = out / "pairs.txt"
        pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
        with quiet_glog(pycolmap):
            kept, exif = write_database(
                pycolmap, db_path, root, names, paths, feats, pairs, matches, max_side, min_matches
            )
            logger.info("COLMAP: geometric verification of %d matched pairs, then %s mapping", kept, mapper)
            verification = pycolmap.TwoViewGeometryOptions()
            verification.ransac.random_seed = 0  # the same input, the same two-view geometries
            verification.min_num_inliers = MIN_INLIERS
            pycolmap.verify_matches(str(db_path), str(pairs_file), verification)
        kept_images = [images[i] for i in keep]
        best, geo, health, runs = _map(
            pycolmap, db_path, root, out, names, kept_images, exif, attempts, mapper, every
        )
        if best is None:
            raise DatasetError(
                f"{source}: COLMAP registered no model from {kept} matched pairs: too little overlap between the photos"
            )
        best.write_binary(str(out))
        about = {
            "preset": preset or PRESET,
            "features": features,
            "images": str(root),
            "mapper": mapper,
            "geo": geo,
        }
        (out / ABOUT).write_text(json.dumps({**about, "health": health.to_dict()}, indent=1))
        shutil.rmtree(out / "models", ignore_errors=True)
        shutil.rmtree(out / "work", ignore_errors=True)
        res = SfmResult(
            out,
            len(names),
            best.num_reg_images(),
            best.num_points3D(),
            len(pairs),
            best.compute_mean_reprojection_error(),
            health,
            geo,
            runs,
        )
        logger.info(
            "model in %s: %d of %d photos registered, %d 3D points, mean reprojection error %.2f px%s",
            out,
            res.registered,
            res.images,
            res.points,
            res.reprojection_px,
            f" (the best of {len(runs)} mapping attempts)" if len(runs) > 1 else "",
        )
        for problem in health.problems:
            logger.warning("the model disagrees with its photos: %s", problem)
        return res


def _photos(source: Path, image_root: Path | None):
    """(images, their names under root, root) of a dataset's photos (database then queries, once each),
    named from the dataset's folder or image_root; refused in one line when they cannot be."""
    from .datasets import load_dataset

    ds = load_dataset(source)
    images = list(dict.fromkeys([*ds.database, *ds.queries]))
    if len(images) < 2:
        raise DatasetError(f"{source}: structure from motion needs at least 2 photos, found {len(images)}")
    if image_root is not None and not Path(image_root).is_dir():
        raise ConfigError(f"--image-root {image_root}: not a folder")
    given = (
        image_root if image_root is not None else ds.root if Path(ds.root).is_dir() else Path(ds.root).parent
    )
    root = Path(os.path.abspath(given))
    try:  # names as the folder shows them (a symlinked photo keeps its name in the folder)
        names = [Path(os.path.abspath(im.path)).relative_to(root).as_posix() for im in images]
    except ValueError:
        outside = next(im.path for im in images if not Path(os.path.abspath(im.path)).is_relative_to(root))
        hint = "" if image_root is not None else "; give the folder that holds them all with --image-root"
        raise ConfigError(f"{source}: the photos are not all under {root} (e.g. {outside}){hint}") from None
    return images, names, root


@contextmanager
def _left_as_found(out: Path):
    """Make the output folder; a failed run leaves it as it found it (absent, or empty)."""
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield
    except BaseException:
        if made:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for p in out.iterdir():
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        raise


def _map(pycolmap, db_path, root, out, names, images, exif, attempts: int, mapper: str, every: bool):
    """(model, geo frame, health, the attempts: a dict each) of COLMAP's mapping (MAPPERS), run with
    another seed while its largest model is not a healthy model of (nearly) every photo (every: all
    attempts, the benchmark's repeatability), up to attempts times: the
    mapper's result can change with its seed (the incremental mapper's on Lund's 29 photos: 29, 19, 6
    registered for seeds 0-2), and the check (vpr.sfm_check) tells a good one. The best is kept: healthy
    first, then the most photos, then the closest to GPS. (None, ...) when no attempt made a model."""
    best, key, runs = (None, None, None), None, []
    enu, frame = gps_enu(images)  # the same for every attempt
    for seed in range(attempts):
        if mapper == "global":
            options, run = pycolmap.GlobalPipelineOptions(), pycolmap.global_mapping
        else:
            options, run = pycolmap.IncrementalPipelineOptions(), pycolmap.incremental_mapping
            options.mapper.init_min_tri_angle = INIT_MIN_TRI_ANGLE
        options.random_seed = seed
        pycolmap.set_random_seed(seed)
        folder = out / "models" / str(seed)
        folder.mkdir(parents=True, exist_ok=True)
        with quiet_glog(pycolmap, 3):
            models = run(str(db_path), str(root), str(folder), options)
        if not models:
            logger.info("mapping attempt %d: no model", seed + 1)
            runs.append({"seed": seed, "registered": 0, "ok": False})
            continue
        model = max(models.values(), key=lambda r: r.num_reg_images())
        geo = geo_register(pycolmap, model, names, enu, frame)
        health = model_health(model, names, enu, exif, geo)
        error = (health.gps_error_m or {}).get("median", 0.0)
        runs.append(
            {
                "seed": seed,
                "registered": model.num_reg_images(),
                "points": model.num_points3D(),
                "ok": health.ok,
                "gps_error_m": health.gps_error_m,
                "focal_ratio": health.focal_ratio,
            }
        )
        this = (health.ok, model.num_reg_images(), -error)
        logger.info(
            "mapping attempt %d: %d of %d photos registered%s; %s",
            seed + 1,
            model.num_reg_images(),
            len(names),
            "" if health.gps_error_m is None else f", {error:.1f} m from GPS at the median",
            "healthy" if health.ok else f"{len(health.problems)} problem(s)",
        )
        if key is None or this > key:
            best, key = (model, geo, health), this
        if health.ok and model.num_reg_images() >= WHOLE * len(names) and not every:
            break
    return (*best, runs)
