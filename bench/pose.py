"""`python -m bench.run pose`: 6-DoF pose queries (vpr.pose) measured.

- sacre_coeur leave-one-out: `vpr sfm` on the 10 photos, an index of them with the model (`--sfm`), then each
  photo localized with its own image left out of the candidates (so none of its own observations is
  matched; the model's 3D points were triangulated with it), against its pose in the full model: rotation
  error, centre error as a fraction of the scene's extent (vpr.colmap.SceneModel.extent).
- the same, strictly: for each photo a model and an index of the other nine only (`vpr sfm` on nine), the
  photo localized against it, and the nine-photo model aligned to the full one by its nine camera centres
  (a similarity, Umeyama 1991) to compare.
- lund leave-one-out: the same on Lund's 29 geotagged photos, whose `vpr sfm` model is in metres (errors
  in metres), with the query's focal length the model's for the same camera (vpr.pose.calibrated) and the
  EXIF one.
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
        out["sacre_coeur_strict"] = _strict_leave_one_out(photos, work / "sacre_coeur", args.workers)
    else:
        print(f"sacre_coeur skipped: {photos} not found")
    if (Path(args.data) / "lund").is_dir():
        out["lund"] = _lund(Path(args.data) / "lund", work / "lund")
    out["synth"] = _synth(work / f"city_{args.places}", args.places)
    return out


def _localize(retriever, path: Path, leave_out: str | None = None):
    img = read_image(path)
    t0 = time.perf_counter()
    res = retriever.query(img, top_k=10, pose=leave_out is None, exif=path)
    if leave_out is not None:  # the photo's own image is not a candidate
        qf, _ = retriever.encode(img)
        positions = [m.pos for m in res.matches if m.name != leave_out]
        pose, why = retriever.pose(qf, positions, img.shape[:2], path)
        return pose, why, (time.perf_counter() - t0) * 1e3
    return res.pose, res.pose_reason, res.timings_ms.get("pose", 0.0)


def _model_and_index(photos: Path, work: Path):
    """(the model, the dataset, the index folder) of `vpr sfm` on photos and an `accurate` index with it,
    built under work once (reused on a rerun)."""
    model_dir = work / "model"
    if not (model_dir / "images.bin").is_file():
        sfm(photos, model_dir)
    ds = load_dataset(photos)
    idx_dir = work / "index"
    if not (idx_dir / "CURRENT").is_file():
        build.main(config.resolve("accurate", {}), ds, idx_dir, preset="accurate", sfm=model_dir)
    return read_model(model_dir), ds, idx_dir


def _leave_one_out(photos: Path, work: Path) -> dict:
    model, ds, idx_dir = _model_and_index(photos, work)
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


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) with dst ~ s R src + t in the least-squares sense (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean())
    return s, R, mu_d - s * R @ mu_s


def _without(full_dir: Path, name: str, out: Path) -> None:
    """The full model with one photo taken out: its observations deleted, the points it leaves with fewer
    than two observations dropped, then bundle adjustment (pycolmap); written to out."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(full_dir))
    image = next(im for im in rec.images.values() if im.name == name)
    rec.deregister_frame(image.frame_id)
    for pid in list(rec.point3D_ids()):
        if rec.points3D[pid].track.length() < 2:
            rec.delete_point3D(pid)
    pycolmap.bundle_adjustment(rec, pycolmap.BundleAdjustmentOptions())
    out.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out))


def _lund(photos: Path, work: Path) -> dict:
    """Lund's 29 geotagged photos: `vpr sfm` (geo-registered, metres), an `accurate` index with it, each
    photo localized with its own image left out, against its pose in the model; the query's focal length
    the model's own for the camera (vpr.pose.calibrated, the default) and the EXIF one (as before it)."""
    model, ds, idx_dir = _model_and_index(photos, work)
    rows, out = {}, {}
    with Index.load(idx_dir) as index:
        r = Retriever(index)
        for focal in ("model", "exif"):
            if focal == "exif":  # as an index without the photos' EXIF focal lengths: no calibration
                index.scene.exif_focal = np.full(len(index.scene), np.nan)
            errors = []
            for im in ds.database:
                pose, why, _ = _localize(r, im.path, leave_out=im.name)
                gt = model.images.get(im.name)
                if gt is None or pose is None:
                    rows.setdefault(im.name, {})[focal] = why or "not in the model"
                    continue
                re = rotation_error_deg(pose.R, gt.R)
                pe = float(np.linalg.norm(pose.centre - gt.centre))
                errors.append((re, pe))
                rows.setdefault(im.name, {})[focal] = (
                    f"{pose.inliers} / {re:.2f} / {pe:.2f} ({pose.camera.source})"
                )
            e = np.array(errors).reshape(-1, 2)
            out[focal] = {
                "localized": len(e),
                "median_m": float(np.median(e[:, 1])) if len(e) else None,
                "max_m": float(e[:, 1].max()) if len(e) else None,
                "within_2deg_1m": int(((e[:, 0] < 2) & (e[:, 1] < 1)).sum()),
            }
    print(f"\nlund leave-one-out ({len(model.images)} of {len(ds.database)} registered, metres of UTM):")
    print("| photo | the model's focal: PnP inliers / rotation (deg) / centre (m) | EXIF's focal: the same |")
    print("|---|---|---|")
    for name, cells in rows.items():
        print(f"| {name} | {cells.get('model', '-')} | {cells.get('exif', '-')} |")
    for focal, o in out.items():
        print(
            f"{focal} focal: {o['localized']} localized, centre error median {o['median_m']:.2f} m, max "
            f"{o['max_m']:.2f} m, {o['within_2deg_1m']} within (2 deg, 1 m)"
        )
    return out


def _strict_leave_one_out(photos: Path, work: Path, workers=None) -> dict:
    """Two stricter leave-one-outs: the full model with the photo taken out and re-adjusted (`excluded`),
    and a model `vpr sfm` builds from the other nine (`rebuilt`); each aligned to the full model by the
    nine camera centres (a similarity) before the photo's pose is compared."""
    import shutil

    full = read_model(work / "model")
    extent = full.extent()
    names = sorted(full.images)
    out = {}
    for variant in ("excluded", "rebuilt"):
        rows, ok = [], 0
        for name in names:
            folder = work / variant / name
            nine = folder / "photos"
            if not (folder / "model" / "images.bin").is_file():
                shutil.rmtree(folder, ignore_errors=True)
                nine.mkdir(parents=True)
                for other in names:
                    if other != name:
                        (nine / other).symlink_to((photos / other).resolve())
                if variant == "rebuilt":
                    sfm(nine, folder / "model", workers=workers)
                else:
                    _without(work / "model", name, folder / "model")
                    shutil.copy(work / "model" / "vpr.json", folder / "model" / "vpr.json")
            model = read_model(folder / "model")
            idx_dir = folder / "index"
            if not (idx_dir / "CURRENT").is_file():
                conf = config.resolve("accurate", {"xfeat": {"enabled": False}})
                build.main(
                    conf,
                    load_dataset(nine),
                    idx_dir,
                    preset="accurate",
                    sfm=folder / "model",
                    workers=workers,
                )
            common = [n for n in model.images if n in full.images and n != name]
            s, R, t = similarity(
                np.array([model.images[n].centre for n in common]),
                np.array([full.images[n].centre for n in common]),
            )
            # how far the two models disagree on the photos both hold, after the alignment
            agree_r = float(
                np.median([rotation_error_deg(model.images[n].R @ R.T, full.images[n].R) for n in common])
            )
            agree_c = float(
                np.median(
                    [
                        np.linalg.norm(s * R @ model.images[n].centre + t - full.images[n].centre) / extent
                        for n in common
                    ]
                )
            )
            with Index.load(idx_dir) as index:
                pose, why, _ = _localize(Retriever(index), photos / name)
            gt = full.images[name]
            if pose is None:
                rows.append((name, len(common), None, None, None, agree_r, agree_c, why))
                continue
            re = rotation_error_deg(pose.R @ R.T, gt.R)
            pe = float(np.linalg.norm(s * R @ pose.centre + t - gt.centre)) / extent
            ok += re < 2 and pe < 0.05
            rows.append((name, len(common), pose.inliers, re, pe, agree_r, agree_c, None))
        print(
            f"\nsacre_coeur, leave-one-out, {variant} (the model of the other nine aligned by their camera centres):"
        )
        print(
            "| photo | others registered | PnP inliers | rotation error (deg) | centre error (% of extent) | "
            "the two models on the others: rotation (deg) / centre (%) |"
        )
        print("|---|---|---|---|---|---|")
        for name, reg, inl, re, pe, ar, ac, why in rows:
            agree = f"{ar:.2f} / {100 * ac:.2f}"
            if inl is None:
                print(f"| {name} | {reg} | - | - | {why} | {agree} |")
            else:
                print(f"| {name} | {reg} | {inl} | {re:.2f} | {100 * pe:.2f} | {agree} |")
        print(f"within 2 deg and 5% of the extent: {ok} of {len(rows)}")
        out[variant] = {"within": ok, "photos": len(rows)}
    return out
