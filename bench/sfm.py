"""`python -m bench.run sfm`: `vpr sfm` on real photos, each mapper run with 5 seeds (every attempt, not
only until one is healthy), so the table says whether the same photos give the same model: `lund`'s 29
geotagged photos of one street (180 m, forward motion), its 15 alternate frames, and Sacre Coeur's 10
tourist photos (no GPS). Per set and mapper: photos registered and the health check's verdict per seed,
camera centres against GPS after alignment (median and worst photo, metres; the range over the seeds),
focal lengths against EXIF, 3D points."""

from __future__ import annotations

import shutil
from pathlib import Path

from vpr.sfm import main as sfm

from . import results

SEEDS = 5


def photo_sets(data: Path, work: Path) -> dict[str, Path]:
    """name -> folder of each set present (lund's alternate frames as a folder of links)."""
    out = {}
    lund = data / "lund"
    if lund.is_dir():
        photos = sorted(lund.glob("*.jpg"))
        out[f"lund, {len(photos)} photos of one street"] = lund
        half = work / "lund_alternate"
        half.mkdir(parents=True, exist_ok=True)
        for p in photos[::2]:
            link = half / p.name
            if not link.exists():
                link.symlink_to(p.resolve())
        out[f"lund, its {len(photos[::2])} alternate frames"] = half
    if (data / "sacre_coeur").is_dir():
        out["sacre_coeur, 10 tourist photos (no GPS)"] = data / "sacre_coeur"
    return out


def _span(values, fmt: str) -> str:
    """`a` when every value is a, else `a-b` (min-max); `-` for none."""
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)}-{fmt.format(hi)}"


def row(res, photos: int) -> dict:
    """The table's cells of one set and mapper from its attempts (vpr.sfm.SfmResult.attempts)."""
    runs = res.attempts
    gps = [r.get("gps_error_m") or {} for r in runs]
    focal = [r.get("focal_ratio") or {} for r in runs]
    return {
        "registered per seed": " / ".join(str(r["registered"]) for r in runs) + f" of {photos}",
        "healthy seeds": f"{sum(r['ok'] for r in runs)} of {len(runs)}",
        "GPS error median, m": _span([g.get("median") for g in gps], "{:.1f}"),
        "GPS error max, m": _span([g.get("max") for g in gps], "{:.1f}"),
        "focal / EXIF": _span([f.get("min") for f in focal] + [f.get("max") for f in focal], "{:.2f}"),
        "3D points": _span([r.get("points") for r in runs], "{:,}"),
    }


def bench_sfm(args) -> dict:
    work = Path(args.work) / "sfm"
    rows = {}
    for name, folder in photo_sets(Path(args.data), work).items():
        photos = len(list(folder.glob("*.jpg")))
        for mapper in ("global", "incremental"):
            out = work / "models" / f"{folder.name}_{mapper}"
            shutil.rmtree(out, ignore_errors=True)
            res = sfm(folder, out, attempts=SEEDS, mapper=mapper, every=True)
            rows[f"{name}: {mapper}"] = row(res, photos)
            print(name, mapper, rows[f"{name}: {mapper}"], flush=True)
    legend = (
        f"`vpr sfm` with each mapper, {SEEDS} seeds each (all run). GPS error: camera centres against their "
        "photos' GPS after the similarity alignment, the range over the seeds that aligned; lund's last "
        "3 photos carry one GPS position (the phone's fix stuck while the walk went on), so 10-16 m at "
        "worst is the GPS's. "
    )
    table = {"columns": list(next(iter(rows.values()))), "rows": rows, "legend": legend}
    if getattr(args, "results", None):
        print(f"wrote {results.save(args.results, table)}")
    print(results.render(results.record("sfm", table)))
    return rows
