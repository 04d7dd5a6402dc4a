"""`python -m bench.run pose`: 6-DoF pose queries (vpr.pose) measured.

- sacre_coeur leave-one-out: `vpr sfm` on the 10 photos, an index of them with the model (`--sfm`), then each
  photo localized with its own image left out of the candidates (so none of its own observations is
  matched; the model's 3D points were triangulated with it), against its pose in the full model: rotation
  error, centre error as a fraction of the scene's extent (vpr.colmap.SceneModel.extent).
- a synthetic city rendered with known poses (`vpr synth --sfm`): the index with the database's model, the
  queries' true poses from OUT/sparse_queries: median errors (metres, degrees) and the fractions under
  the (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) thresholds."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vpr import config
from vpr.colmap import read_model, rotation_error_deg
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth
from vpr.images import read_image
from vpr.index import build
from vpr.index.loaded import Index
from vpr.metrics import pose_recall
from vpr.retrieval import Retriever
from vpr.sfm import main as sfm


def bench_pose(args) -> dict:
    work = Path(args.work) / "pose"
    out = {}
    photos = Path(args.data) / "sacre_coeur"
    if photos.is_dir():
        out["sacre_coeur"] = _leave_one_out(photos, work / "sacre_coeur")
    else:
        print(f"sacre_coeur skipped: {photos} not found")
    out["synth"] = _synth(work / f"city_{args.places}", args.places)
    return out


def _localize(retriever, path: Path, leave_out: str | None = None):
    img = read_image(path)
    t0 = time.perf_counter()
    res = retriever.query(img, top_k=10, pose=leave_out is None, exif=path.read_bytes())
    if leave_out is not None:  # the photo's own image is not a candidate
        from vpr.pose import intrinsics, localize

        qf, _ = retriever.encode(img)
        positions = [m.pos for m in res.matches if m.name != leave_out]
        h, w = img.shape[:2]
        cam = intrinsics(w, h, path.read_bytes(), retriever.options.pose["focal_prior"])
        pose, why = localize(retriever.index, qf.kpts, qf.desc, positions, cam, retriever.options.pose)
        return pose, why, (time.perf_counter() - t0) * 1e3
    return res.pose, res.pose_reason, res.timings_ms.get("pose", 0.0)


def _leave_one_out(photos: Path, work: Path) -> dict:
    model_dir = work / "model"
    if not (model_dir / "images.bin").is_file():
        sfm(photos, model_dir)
    model = read_model(model_dir)
    ds = load_dataset(photos)
    idx_dir = work / "index"
    if not (idx_dir / "CURRENT").is_file():
        build.main(config.resolve("accurate", {}), ds, idx_dir, preset="accurate", sfm=model_dir)
    extent = model.extent()
    rows, ok = [], 0
    with Index.load(idx_dir) as index:
        r = Retriever(index)
        for im in ds.database:
            pose, why, _ = _localize(r, im.path, leave_out=im.name)
            gt = model.images.get(im.name)
            if gt is None or pose is None:
                rows.append((im.name, None, None, None, why or "not in the model"))
                continue
            re = rotation_error_deg(pose.R, gt.R)
            pe = float(np.linalg.norm(pose.centre - gt.centre)) / extent
            ok += re < 2 and pe < 0.05
            rows.append((im.name, pose.inliers, re, pe, pose.camera.source))
    print(f"\nsacre_coeur leave-one-out ({len(model.images)} of {len(ds.database)} registered by vpr sfm):")
    print("| photo | PnP inliers | rotation error (deg) | centre error (% of extent) | focal length |")
    print("|---|---|---|---|---|")
    for name, inl, re, pe, src in rows:
        if inl is None:
            print(f"| {name} | - | - | - | {src} |")
        else:
            print(f"| {name} | {inl} | {re:.2f} | {100 * pe:.2f} | {src} |")
    print(f"within 2 deg and 5% of the extent: {ok} of {len(rows)}")
    return {"within": ok, "photos": len(rows), "registered": len(model.images)}


def _synth(root: Path, places: int) -> dict:
    if not (root / "sparse_queries" / "images.txt").is_file():
        synth(SynthConfig(places=places, seed=3, viewpoint=1.0, appearance=1.0), root, models=True)
    ds = load_dataset(root)
    idx_dir = root.parent / f"{root.name}_index"
    if not (idx_dir / "CURRENT").is_file():
        build.main(config.resolve("default", {}), ds, idx_dir, sfm=root / "sparse")
    truth = read_model(root / "sparse_queries")
    pos_err, rot_err, ms = [], [], []
    with Index.load(idx_dir) as index:
        r = Retriever(index)
        for im in ds.queries:
            pose, _, t = _localize(r, im.path)
            gt = truth.images[f"queries/{im.path.name}"]
            ms.append(t)
            if pose is None:
                pos_err.append(np.nan)
                rot_err.append(np.nan)
                continue
            pos_err.append(float(np.linalg.norm(pose.centre - gt.centre)))
            rot_err.append(rotation_error_deg(pose.R, gt.R))
    res = pose_recall(pos_err, rot_err) | {"pose_ms_p50": float(np.median(ms))}
    print(f"\nsynthetic city, {places} places (seed 3), pose queries against the database's model:")
    print(
        "| queries | localized | median position (m) | median rotation (deg) | 0.25 m, 2 deg | 0.5 m, 5 deg | 5 m, 10 deg | pose ms p50 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print(
        f"| {res['queries']} | {res['localized']} | {res['median_position']:.3f} | {res['median_rotation_deg']:.2f} | "
        f"{100 * res['0.25/2']:.1f}% | {100 * res['0.5/5']:.1f}% | {100 * res['5/10']:.1f}% | {res['pose_ms_p50']:.0f} |"
    )
    return res
