"""JSON views of query results, shared by `vpr query --json` and the service's POST /v1/query."""

from __future__ import annotations

from . import geo
from .retrieval import QueryResult


def result_to_dict(res: QueryResult, index, with_inliers: bool = False) -> dict:
    est = res.estimate
    matches = []
    for m in res.matches:
        d = {
            "id": m.id,
            "name": m.name,
            "lat": m.lat,
            "lon": m.lon,
            "score": round(m.score, 6),
            "inliers": m.inliers,
        }
        if m.xfeat_inliers is not None:  # the tie-break matched it (vpr.tiebreak)
            d["xfeat_inliers"] = m.xfeat_inliers
        if est is not None and m.lat is not None:
            d["distance_m"] = round(float(geo.haversine_m(est.lat, est.lon, m.lat, m.lon)), 2)
        if m.verification is not None and m.verification.model is not None:
            d["model"] = m.verification.model.round(6).tolist()
            if with_inliers:
                v = m.verification
                d["inlier_matches"] = v.matches[v.inliers].tolist()
        matches.append(d)
    pose = {}  # only when asked for: the pose, or why there is none
    if res.pose is not None:
        pose = {"pose": res.pose.to_dict(index.ids_of(res.pose.images).tolist())}
        frame = index.manifest.get("scene", {}).get("geo")
        if frame is not None:  # a geo-registered model: the centre is metres east/north/up of an origin
            pose["pose"]["position"] = geo.enu_position(frame, res.pose.centre)
    elif res.pose_reason is not None:
        pose = {"pose": None, "pose_reason": res.pose_reason}
    return {
        "matches": matches,
        "index_version": index.version,
        "num_keypoints": res.num_keypoints,
        "estimate": None
        if est is None
        else {
            "lat": est.lat,
            "lon": est.lon,
            "uncertainty_m": round(est.uncertainty_m, 2),
            "confidence": round(est.confidence, 4),
            "support": est.support,
        },
        "abstain_reason": res.abstain_reason,
        **pose,
        "timings_ms": {k: round(v, 2) for k, v in res.timings_ms.items()},
    }
