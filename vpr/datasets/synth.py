"""A synthetic geotagged city: a street of distinct textured 3D facades, seen by a database and a query traverse.

Each place is a street-side facade made of 2-4 buildings at different depths (so a lateral offset shows
parallax), with procedurally drawn windows, signs, lettering and wall noise; no texture tile is reused.
The query traverse revisits every place with a changed viewpoint (lateral/forward offset, yaw, pitch),
illumination (gamma, colour cast, contrast), sensor noise, blur and occluders. Images are written with
the benchmark `@UTM...@.jpg` naming into `OUT/images/test/{database,queries}`, so every reader and tool
treats the city like a downloaded benchmark. Output is a pure function of the seed and the parameters.
"""

from __future__ import annotations

import itertools
import math
import os
import string
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import geo
from ..log import logger
from ..parallel import process_pool
from .benchmark import format_name

TEX_W, TEX_H = 1200, 600  # facade texture size in pixels, FACADE_M wide
FACADE_M, FACADE_H_M = 30.0, 15.0
PITCH_DEG = -12.0  # cameras look slightly up at the facades
FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)


@dataclass(frozen=True)
class SynthConfig:
    places: int = 50
    seed: int = 0
    origin_lat: float = 55.7047
    origin_lon: float = 13.1910
    heading_deg: float = 60.0
    spacing_m: float = 30.0
    width: int = 640
    height: int = 480
    viewpoint: float = 1.0  # scales query offsets and rotations
    appearance: float = 1.0  # scales illumination, noise, blur and occlusion changes
    street_m: float = 16.0  # distance from the camera to the facades


def _rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([abs(int(k)) for k in keys])


def _colour(rng, lo=30, hi=230) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, 3))


def _noise_layer(rng, h, w, cells, amp) -> np.ndarray:
    small = rng.normal(0, amp, (cells, max(2, cells * w // h), 3)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _draw_text(rng, img, x0, y0, x1, y1) -> None:
    letters = "".join(rng.choice(list(string.ascii_uppercase + string.digits), int(rng.integers(3, 9))))
    font, scale = FONTS[int(rng.integers(len(FONTS)))], float(rng.uniform(0.8, 2.2))
    thick = int(rng.integers(2, 5))
    (tw, th), _ = cv2.getTextSize(letters, font, scale, thick)
    if x1 - x0 <= tw or y1 - y0 <= th * 2:
        return
    x, y = int(rng.integers(x0, x1 - tw)), int(rng.integers(y0 + th, y1))
    cv2.rectangle(img, (x - 6, y - th - 6), (x + tw + 6, y + 8), _colour(rng), -1)
    cv2.putText(img, letters, (x, y), font, scale, _colour(rng, 0, 255), thick, cv2.LINE_AA)


def _draw_building(rng, img, x0, x1) -> None:
    h = img.shape[0]
    top = int(rng.integers(0, int(h * 0.45)))
    wall = np.array(_colour(rng, 60, 220), np.float32)
    img[top:, x0:x1] = wall
    img[:top, x0:x1] = 0  # sky above the roof line, filled by the renderer
    rows, cols = int(rng.integers(3, 6)), max(2, (x1 - x0) // int(rng.integers(70, 130)))
    win_w, win_h = (x1 - x0) / cols * rng.uniform(0.4, 0.7), (h - top) / rows * rng.uniform(0.35, 0.6)
    frame = _colour(rng, 0, 255)
    for r in range(rows):
        for c in range(cols):
            cx = x0 + (c + 0.5) * (x1 - x0) / cols + rng.normal(0, 3)
            cy = top + (r + 0.5) * (h - top) / rows + rng.normal(0, 3)
            p0 = (int(cx - win_w / 2), int(cy - win_h / 2))
            p1 = (int(cx + win_w / 2), int(cy + win_h / 2))
            glass = _colour(rng, 10, 120) if rng.random() < 0.7 else _colour(rng, 150, 255)
            cv2.rectangle(img, p0, p1, glass, -1)
            cv2.rectangle(img, p0, p1, frame, int(rng.integers(2, 6)))
            if rng.random() < 0.5:  # curtains, plants, reflections: each window differs
                for _ in range(int(rng.integers(1, 4))):
                    q = (int(rng.integers(p0[0], p1[0] + 1)), int(rng.integers(p0[1], p1[1] + 1)))
                    cv2.circle(img, q, int(rng.integers(3, max(4, int(win_w / 3)))), _colour(rng), -1)
    for _ in range(int(rng.integers(3, 7))):  # signs, posters, lettering
        _draw_text(rng, img, x0, top, x1, h)
    for _ in range(int(rng.integers(4, 10))):  # graffiti, pipes, stains
        centre = rng.integers([x0, top], [x1, h])
        pts = (centre + rng.integers(-60, 61, size=(int(rng.integers(3, 6)), 2))).astype(np.int32)
        cv2.fillPoly(img, [pts], _colour(rng)) if rng.random() < 0.5 else cv2.polylines(
            img, [pts], False, _colour(rng), int(rng.integers(2, 6))
        )


@lru_cache(maxsize=8)
def facade(seed: int, place: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, float]]]:
    """A place's facade texture [TEX_H, TEX_W, 3] uint8, its wall mask [TEX_H, TEX_W] uint8 and its
    buildings (x0, x1, depth offset in m)."""
    rng = _rng(seed, place, 7)
    img = np.zeros((TEX_H, TEX_W, 3), np.uint8)
    cuts = np.sort(rng.choice(np.arange(200, TEX_W - 200, 50), int(rng.integers(1, 4)), replace=False))
    edges = [0, *cuts.tolist(), TEX_W]
    blocks = []
    for x0, x1 in itertools.pairwise(edges):
        _draw_building(rng, img, x0, x1)
        blocks.append((x0, x1, float(rng.uniform(-2.0, 3.0))))
    wall = (img.max(axis=2) > 0).astype(np.uint8) * 255
    texture = img.astype(np.float32) + _noise_layer(rng, TEX_H, TEX_W, 24, 14) + rng.normal(0, 6, img.shape)
    return np.clip(texture, 0, 255).astype(np.uint8), wall, blocks


def _rotation(yaw, pitch, roll) -> np.ndarray:
    return (
        cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
        @ cv2.Rodrigues(np.array([pitch, 0.0, 0.0]))[0]
        @ cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
    )


def _background(rng, w, h) -> np.ndarray:
    sky = np.linspace(1.0, 0.6, h)[:, None, None] * np.array(_colour(rng, 150, 255), np.float32)
    img = np.broadcast_to(sky, (h, w, 3)).copy()
    img[h // 2 + 40 :] = np.array(_colour(rng, 60, 120), np.float32)  # road
    return img


def render_view(
    cfg: SynthConfig,
    place: int,
    offset_m: float,
    forward_m: float,
    yaw: float,
    pitch: float,
    roll: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """A pinhole view [H, W, 3] float32 of place's facade and its neighbours from a displaced camera."""
    w, h = cfg.width, cfg.height
    f = 0.8 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    R = _rotation(yaw, pitch, roll)
    C = np.array([offset_m, -1.6, forward_m])  # camera centre, y down, facades at +z
    img = _background(rng, w, h)
    s = FACADE_M / TEX_W
    for nb in (place - 1, place, place + 1):
        if not 0 <= nb < cfg.places:
            continue
        tex, wall, blocks = facade(cfg.seed, nb)
        x_shift = (nb - place) * FACADE_M - FACADE_M / 2
        for x0, x1, depth in blocks:
            d = cfg.street_m + depth
            # texture (u, v) -> 3D point on the plane z = d, then into the camera
            M = np.array([[s, 0, x_shift], [0, s, -FACADE_H_M], [0, 0, d]])
            H = K @ R @ (M - np.outer(C, [0, 0, 1]))
            H = H @ np.array([[1, 0, x0], [0, 1, 0], [0, 0, 1.0]])
            sub = np.ascontiguousarray(tex[:, x0:x1])
            mask = np.ascontiguousarray(wall[:, x0:x1])  # sky above the roofline stays see-through
            warped = cv2.warpPerspective(sub, H, (w, h), flags=cv2.INTER_LINEAR)
            wmask = cv2.warpPerspective(mask, H, (w, h), flags=cv2.INTER_NEAREST) > 0
            img[wmask] = warped[wmask]
    return img


def _photometric(img: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Illumination, colour cast, contrast, occluders, blur and noise, scaled by strength."""
    h, w = img.shape[:2]
    for _ in range(int(rng.integers(0, 3 * strength + 1))):  # cars, people, poles
        cx, cy = int(rng.integers(0, w)), int(rng.integers(h // 3, h))
        ax, ay = int(rng.integers(20, 20 + 60 * strength)), int(rng.integers(20, 20 + 90 * strength))
        cv2.ellipse(img, (cx, cy), (ax, ay), 0, 0, 360, [float(c) for c in _colour(rng, 0, 255)], -1)
    x = img / 255.0
    x = x ** math.exp(rng.uniform(-0.45, 0.45) * strength)  # gamma
    x = x * (1 + rng.uniform(-0.2, 0.2, 3) * strength)  # colour cast
    x = (x - 0.5) * (1 + rng.uniform(-0.3, 0.15) * strength) + 0.5 + rng.uniform(-0.1, 0.1) * strength
    x = np.clip(x * 255, 0, 255).astype(np.float32)
    sigma = rng.uniform(0, 1.2) * strength
    if sigma > 0.2:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    x += rng.normal(0, 1 + 4 * strength, x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def place_position(cfg: SynthConfig, place: int) -> tuple[float, float]:
    """Easting/northing offsets (m) of a place along a gently curving route from the origin."""
    t = place * cfg.spacing_m
    heading = math.radians(cfg.heading_deg) + 0.4 * math.sin(t / 400.0)
    return t * math.sin(heading), t * math.cos(heading)


def _view_params(cfg: SynthConfig, place: int, query: bool):
    """(the view's random generator, after its camera's draws; offset, forward, yaw, pitch, roll)."""
    rng = _rng(cfg.seed, place, 2 if query else 1)
    v = cfg.viewpoint if query else 0.25
    offset, forward = rng.uniform(-2.5, 2.5) * v, rng.uniform(-1.5, 1.5) * v
    yaw, pitch, roll = (
        math.radians(rng.uniform(-12, 12) * v),
        math.radians(PITCH_DEG + rng.uniform(-3, 3) * v),
        math.radians(rng.uniform(-2, 2) * v),
    )
    return rng, (offset, forward, yaw, pitch, roll)


def view_camera(cfg: SynthConfig, place: int, query: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K [3, 3] in OpenCV's pixel convention, R world to camera, centre [3]) of a rendered view, in the
    street's frame: x along the facades (a place every FACADE_M), y down, z towards them (metres)."""
    _, (offset, forward, yaw, pitch, roll) = _view_params(cfg, place, query)
    f = 0.8 * cfg.width
    K = np.array([[f, 0, cfg.width / 2], [0, f, cfg.height / 2], [0, 0, 1.0]])
    return K, _rotation(yaw, pitch, roll), np.array([offset + place * FACADE_M, -1.6, forward])


def facade_points(cfg: SynthConfig, place: int, xy: np.ndarray, query: bool = False) -> np.ndarray:
    """The 3D points [N, 3] (street frame; NaN: sky or road) that pixels xy [N, 2] of a view show: each
    pixel's ray to the nearest facade wall it meets (place's and its neighbours' buildings)."""
    K, R, C = view_camera(cfg, place, query)
    rays = (np.linalg.inv(K) @ np.c_[xy, np.ones(len(xy))].T).T @ R  # world directions (R^T d)
    best = np.full(len(xy), np.inf)
    out = np.full((len(xy), 3), np.nan)
    s = FACADE_M / TEX_W
    for nb in (place - 1, place, place + 1):
        if not 0 <= nb < cfg.places:
            continue
        _, wall, blocks = facade(cfg.seed, nb)
        x_left = nb * FACADE_M - FACADE_M / 2
        for x0, x1, depth in blocks:
            lam = (cfg.street_m + depth - C[2]) / np.where(rays[:, 2] > 1e-9, rays[:, 2], np.nan)
            X = C + lam[:, None] * rays
            u, v = (X[:, 0] - x_left) / s, (X[:, 1] + FACADE_H_M) / s
            ok = (lam > 0) & (u >= x0) & (u < x1) & (v >= 0) & (v < TEX_H) & (lam < best)
            ok[ok] = wall[v[ok].astype(int), u[ok].astype(int)] > 0
            best[ok], out[ok] = lam[ok], X[ok]
    return out


def _view(cfg: SynthConfig, place: int, query: bool) -> tuple[np.ndarray, dict]:
    rng, (offset, forward, yaw, pitch, roll) = _view_params(cfg, place, query)
    img = render_view(cfg, place, offset, forward, yaw, pitch, roll, rng)
    img = _photometric(img, rng, cfg.appearance if query else 0.3)
    e0, n0, zone = geo.latlon_to_utm(cfg.origin_lat, cfg.origin_lon)
    de, dn = place_position(cfg, place)
    heading = math.radians(cfg.heading_deg)
    # the camera looks sideways at the facades: an offset along the facade is an offset along the route
    east = e0 + de + offset * math.sin(heading) + rng.normal(0, 1.0)
    north = n0 + dn + offset * math.cos(heading) + rng.normal(0, 1.0)
    lat, lon = geo.utm_to_latlon(east, north, zone)
    meta = {
        "east": east,
        "north": north,
        "zone": zone,
        "lat": lat,
        "lon": lon,
        "heading": (cfg.heading_deg + 90 + math.degrees(yaw)) % 360,
    }
    return img, meta


def _write_place(args) -> int:
    cfg_dict, place, out = args
    cfg = SynthConfig(**cfg_dict)
    for query, sub in ((False, "database"), (True, "queries")):
        img, m = _view(cfg, place, query)
        zone_number, zone_letter = int(m["zone"][:-1]), m["zone"][-1]
        name = format_name(
            m["east"],
            m["north"],
            zone_number,
            zone_letter,
            m["lat"],
            m["lon"],
            pano_id=f"s{cfg.seed}p{place:06d}",
            heading=m["heading"],
            note=sub[0],
        )
        cv2.imwrite(str(Path(out) / "images" / "test" / sub / name), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    return place


def write_models(cfg: SynthConfig, out: Path) -> tuple[Path, Path]:
    """COLMAP text models of a rendered city: OUT/sparse, the database views with their true poses and a
    3D point (ray-cast into the facades) for each keypoint of the default RootSIFT extraction, for
    `vpr index --sfm`; OUT/sparse_queries, the query views' true poses (no points), to score pose queries."""
    from ..colmap import to_colmap, write_text_model
    from ..features import get_extractor
    from ..images import as_gray, read_image

    extractor = get_extractor("rootsift", {})
    folder = out / "images" / "test"
    cams, db, queries, points = [], [], [], []
    for sub, views in (("database", db), ("queries", queries)):
        names = {_place_of(p.name): p for p in (folder / sub).iterdir() if p.suffix == ".jpg"}
        for place in range(cfg.places):
            path = names[place]
            K, R, C = view_camera(cfg, place, sub == "queries")
            obs = []
            if sub == "database":
                feats = extractor(as_gray(read_image(path)))  # as the indexer sees it
                xy = to_colmap(feats.kpts, cfg.width / feats.size[0])  # COLMAP's pixels
                X = facade_points(cfg, place, xy - 0.5)  # the renderer's (OpenCV's)
                ok = np.nonzero(np.isfinite(X[:, 0]))[0]
                obs = [(xy[k, 0], xy[k, 1], len(points) + n) for n, k in enumerate(ok)]
                points += list(X[ok])
            cams.append((K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5, cfg.width, cfg.height))
            views.append((f"{sub}/{path.name}", len(cams) - 1, R, -R @ C, obs))
    write_text_model(out / "sparse", cams, db, np.array(points).reshape(-1, 3))
    write_text_model(out / "sparse_queries", cams, queries)
    logger.info("wrote the database's COLMAP model (%d 3D points) to %s", len(points), out / "sparse")
    return out / "sparse", out / "sparse_queries"


def _place_of(name: str) -> int:
    """The place of a rendered view from its name's pano_id field (s{seed}p{place})."""
    return int(name.split("@")[7].rsplit("p", 1)[1])


def main(cfg: SynthConfig, out: Path, workers: int | None = None, models: bool = False) -> Path:
    """Write the city to out (a benchmark root) and return it; models: its COLMAP models too
    (write_models)."""
    if cfg.places < 1:
        from ..errors import ConfigError

        raise ConfigError("places must be >= 1")
    for sub in ("database", "queries"):
        (out / "images" / "test" / sub).mkdir(parents=True, exist_ok=True)
    workers = workers or os.cpu_count() or 1
    jobs = [(asdict(cfg), i, str(out)) for i in range(cfg.places)]
    logger.info("rendering a synthetic city of %d places (seed %d) into %s", cfg.places, cfg.seed, out)
    if workers == 1 or cfg.places < 8:  # in this process: its OpenCV threads as they are
        for job in tqdm(jobs, desc="synth", unit="place"):
            _write_place(job)
    else:
        with process_pool(workers) as pool:
            list(tqdm(pool.map(_write_place, jobs, chunksize=4), total=len(jobs), desc="synth", unit="place"))
    if models:
        write_models(cfg, out)
    return out
