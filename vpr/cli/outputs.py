"""What `vpr query` writes besides its printed answers: a CSV of the matches, hloc's pairs file, and the
estimates as GeoJSON."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from ..errors import VprError
from ..log import logger


def write_outputs(args, answers: list[tuple]) -> None:
    """answers: (query name, answer) per query, with the query's path and its database pair paths when
    the queries were images."""
    if args.csv:
        with Path(args.csv).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["query", "rank", "id", "name", "score", "inliers", "lat", "lon"])
            for name, out, *_ in answers:
                for rank, m in enumerate(out["matches"], 1):
                    w.writerow(
                        [name, rank, m["id"], m["name"], m["score"], m.get("inliers"), m["lat"], m["lon"]]
                    )
        logger.info("wrote the top %d of %d queries to %s", args.top_k, len(answers), args.csv)
    if args.pairs:
        write_pairs(Path(args.pairs), [(q, db) for _, _, q, db in answers], args.image_root)
    if args.geojson:
        Path(args.geojson).write_text(json.dumps(geojson([a[:2] for a in answers]), indent=1))
        logger.info("wrote the estimates of %d queries to %s", len(answers), args.geojson)


def same_file(query: Path, db_path: Path) -> bool:
    try:
        return db_path.resolve() == query.resolve()
    except OSError:
        return False


def write_pairs(out: Path, pairs: list[tuple[Path, list[Path]]], image_root: str | None) -> None:
    """`query database` per line (hloc's pairs format, COLMAP's image-pairs matching), both names relative
    to one root: image_root, else the deepest folder holding every image named."""
    import os

    every = [p.resolve() for q, dbs in pairs for p in (q, *dbs)]
    if image_root is not None:
        root = Path(image_root).resolve()
        if not root.is_dir():
            raise VprError(f"--image-root {image_root}: no such folder")
        outside = next((p for p in every if not p.is_relative_to(root)), None)
        if outside is not None:
            raise VprError(
                f"--image-root {image_root}: {outside} is not under it; give a folder that holds both sides"
            )
    else:
        root = Path(os.path.commonpath([str(p.parent) for p in every])) if every else Path.cwd()
    names = [
        (q.resolve().relative_to(root).as_posix(), p.resolve().relative_to(root).as_posix())
        for q, dbs in pairs
        for p in dbs
    ]
    spaced = next((n for pair in names for n in pair if any(c.isspace() for c in n)), None)
    if spaced is not None:
        raise VprError(f"--pairs: {spaced!r} has a space, which hloc's and COLMAP's pairs format cannot hold")
    lines = [f"{a} {b}" for a, b in names]
    out.write_text("".join(line + "\n" for line in lines))
    logger.info("wrote %d image pairs to %s; names are relative to %s (--image-root)", len(lines), out, root)


def geojson(answers: list[tuple[str, dict]]) -> dict:
    """A FeatureCollection: one Point per query with an estimate (lon, lat order, as GeoJSON wants); a
    sequence frame's point is its best match's position, with the sequence score."""
    features = []
    for name, out in answers:
        e = out.get("estimate") or out.get("position")
        if e is None:
            continue
        best = out["matches"][0]
        props = {"query": name, "best_id": best["id"], "best_name": best["name"]}
        if "estimate" in out:
            props |= {k: e[k] for k in ("uncertainty_m", "confidence", "support")}
        else:
            props |= {"sequence_score": best["score"], "sequence_frames": out["sequence_frames"]}
        geometry = {"type": "Point", "coordinates": [e["lon"], e["lat"]]}
        features.append({"type": "Feature", "geometry": geometry, "properties": props})
    return {"type": "FeatureCollection", "features": features}
