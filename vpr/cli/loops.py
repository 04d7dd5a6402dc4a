"""`vpr loops FOLDER_OR_VIDEO --out loops.csv`: loop closures over one time-ordered traverse (vpr.loops)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from .args import bounded, positive_int
from .commands import summary


def register(sub) -> None:
    from ..loops import GATES, MIN_INLIERS, MIN_INLIERS_SEQUENCE, MIN_SIMILARITY, default_conf

    p = sub.add_parser(
        "loops",
        help=summary("loops"),
        description="Find where a traverse revisits a place it has seen before (loop closures for "
        "pose-graph SLAM). The frames of a folder (ordered as `vpr query --sequence` orders them: sub-"
        "folders one after another, frames by timestamp, else by the number their names end with) or of "
        "a video form one traverse; each frame is matched against the frames before it, except the "
        "`--window` frames just before it, by the learned descriptor, and its --shortlist candidates are "
        "verified geometrically. A loop is reported only when verified with >= --min-inliers inliers. "
        "With the stream's gate (--gate stream, the default) a frame whose strongest candidate stands out "
        "against the stream's own background (pairs of frames that are not each other's place, and each "
        "frame's rival candidates) so far that fewer than --false-alarms false loops are expected over the "
        "stream is a loop too, however alike its places look; the command says which gate it fitted. "
        "Candidates are ranked by how well the L frames ending at each agree with the L frames ending at "
        "the query (--sequence L, temporal consistency; the first that verifies is the loop), and the "
        "precision-recall curve is over that sequence similarity (each frame's similarities "
        "contrast-enhanced against its --contrast neighbouring candidates first). A trained model "
        "(`vpr train` + `vpr export`, --model) describes the frames instead of the default. When the frames "
        "have place labels (a manifest's `place`, the "
        "`places` layout) or positions, the loops are judged against them: precision, recall and the "
        "precision-recall curve over the inlier threshold.",
    )
    p.add_argument("frames", type=Path, help="folder of frames (any dataset layout vpr reads) or a video")
    p.add_argument("--out", type=Path, required=True, help="loops.csv, or loops.json for JSON")
    p.add_argument(
        "--window",
        type=bounded(int, 0),
        default=default_conf["window"],
        help=f"frames just before a frame that are never its candidates (default {default_conf['window']})",
    )
    p.add_argument(
        "--window-s",
        type=bounded(float, 0),
        default=None,
        help="the exclusion window in seconds instead (needs timestamps: a video's, or the frames')",
    )
    p.add_argument(
        "--shortlist",
        type=positive_int,
        default=default_conf["shortlist"],
        help=f"learned candidates verified per frame (default {default_conf['shortlist']})",
    )
    p.add_argument(
        "--min-inliers",
        type=positive_int,
        default=None,
        help="inliers a loop needs (default: "
        + ", ".join(f"{n} for {v}" for v, n in MIN_INLIERS_SEQUENCE.items())
        + " with sequences, "
        + ", ".join(f"{n} for {v}" for v, n in MIN_INLIERS.items())
        + " for single frames (--sequence 1); precision matters more than recall: a false loop corrupts "
        "a map)",
    )
    p.add_argument(
        "--sequence",
        type=positive_int,
        default=default_conf["sequence"],
        help="temporal consistency: rank candidates by the mean similarity of the L frames ending at "
        f"each with the L frames ending at the query (default {default_conf['sequence']}; 1: each frame "
        "alone, its loop the candidate with the most inliers)",
    )
    p.add_argument(
        "--min-similarity",
        type=bounded(float, -1e6, 1e6),
        default=None,
        help="with sequences: the sequence similarity (the mean of the L frames' contrast-enhanced "
        "similarities, in standard deviations) a loop needs besides its inliers (default "
        f"{MIN_SIMILARITY:g}, where every stream measured kept precision 1; the precision-recall curve "
        "says where it is 1 on yours)",
    )
    p.add_argument(
        "--contrast",
        type=bounded(int, 0),
        default=default_conf["contrast"],
        help="with --sequence: z-normalise each frame's similarities against the candidates this many "
        "frames either side of each (SeqSLAM's local contrast: a place must stand out from its "
        f"neighbours, not just look like the query's pass; default {default_conf['contrast']}, 0: "
        "against all its candidates)",
    )
    p.add_argument(
        "--gate",
        choices=GATES,
        default=default_conf["gate"],
        help="stream (default): geometry alone also closes a loop when it is significant against this "
        "stream's own evidence between unrelated frames (a-contrario); fixed: only the sequence (or, "
        "with --sequence 1, --min-inliers) rule, at its constants (the rule before)",
    )
    p.add_argument(
        "--false-alarms",
        type=bounded(float, 0, 1e6, open_lo=True),
        default=default_conf["false_alarms"],
        help="with --gate stream: the false loops over the whole stream that geometry alone may be "
        f"expected to close (default {default_conf['false_alarms']:g}, chosen by leave-one-stream-out; "
        "smaller is stricter)",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="MODEL.onnx",
        help="learned descriptor from this model (a `vpr export`ed one, trained on the robot's own "
        "route) instead of the default",
    )
    p.add_argument(
        "--stride",
        type=positive_int,
        default=default_conf["stride"],
        help="query every N-th frame (all frames stay candidates; a video: its every N-th frame only)",
    )
    p.add_argument(
        "--verifier",
        choices=tuple(MIN_INLIERS),
        default=default_conf["verifier"],
        help="geometric verification: XFeat (default: matches across day/night and seasons, but needs "
        "more inliers to be sure; counts the matches that agree on one displacement), xfeat-ransac (XFeat, "
        "MAGSAC fundamental-matrix inliers: the rule before) or RootSIFT (faster; same light only)",
    )
    p.add_argument(
        "--radius",
        type=bounded(float, 0, open_lo=True),
        default=25.0,
        help="with positions: a loop is correct within this many metres (default 25)",
    )
    p.add_argument(
        "--tolerance",
        type=bounded(int, 0),
        default=0,
        help="with place labels: frames this many positions from one of the place's count as it (default 0)",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        help="a PNG: the precision-recall curve (and the "
        "traverse with its loops, beside it as NAME_map.png, when frames have positions)",
    )
    p.add_argument("--workers", type=positive_int, default=None, help="extraction processes (default: cores)")
    p.set_defaults(func=run)


def run(args) -> None:
    from ..errors import ConfigError
    from ..loops import collect, decide, loops_conf, stream_gate
    from ..traverse import load_traverse

    if args.out.suffix.lower() not in (".csv", ".json"):
        raise ConfigError(f"--out {args.out}: name a .csv or .json file")
    conf = loops_conf(
        {
            "window": args.window,
            "shortlist": args.shortlist,
            "min_inliers": args.min_inliers,
            "stride": args.stride,
            "verifier": args.verifier,
            "sequence": args.sequence,
            "min_similarity": args.min_similarity,
            "contrast": args.contrast,
            "gate": args.gate,
            "false_alarms": args.false_alarms,
        }
    )
    work = args.out.with_name(args.out.stem + ".work")
    xfeat = args.verifier.startswith("xfeat")
    trav = load_traverse(args.frames, work, args.stride, xfeat, args.workers, args.model)
    limits = trav.window_limits(conf.window, args.window_s)
    # a video keeps only its every stride-th frame: those are all queries
    query_stride = 1 if trav.video else conf.stride
    evidence = collect(trav.learned, trav.features, conf, limits=limits, stride=query_stride)
    gate = stream_gate(evidence, conf) if conf.gate == "stream" else None
    cands = decide(evidence, conf, gate)
    write(args.out, trav, cands)
    found = sum(c.loop for c in cands)
    seq = f", sequences of {conf.sequence}" if conf.sequence > 1 else ""
    rule = "" if gate is not None else f" with >= {conf.min_inliers} {conf.verifier} inliers"
    print(f"{len(trav)} frames ({trav.order}), {len(cands)} queried: {found} loops{rule}{seq} -> {args.out}")
    if conf.sequence > 1:
        by = sum(c.route == "sequence" for c in cands)
        print(
            f"  sequence: {by} loop(s) at similarity >= {conf.min_similarity:g} and >= {conf.min_inliers} inliers"
        )
    if gate is not None:
        by = sum(c.route == "geometry" for c in cands)
        print(f"  {gate.describe(conf.verifier)}: {by} loop(s)")
    judge(args, trav, cands, conf, limits)


def write(path: Path, trav, cands) -> None:
    rows = [
        {
            "query": c.query,
            "query_name": trav.names[c.query],
            "match": "" if c.match is None else c.match,
            "match_name": "" if c.match is None else trav.names[c.match],
            "similarity": round(c.similarity, 5),
            "inliers": c.inliers,
            "loop": c.loop,
            "route": c.route,
        }
        for c in cands
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps({"frames": len(trav), "order": trav.order, "loops": rows}, indent=2))
        return
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["query"])
        w.writeheader()
        w.writerows(rows)


def judge(args, trav, cands, conf, limits) -> None:
    """Precision / recall against the frames' place labels or positions, when they have them."""
    from ..loops import at_threshold, precision_recall, revisits, threshold, truth_kind

    how = truth_kind(trav.images)
    if how is None:
        print("no place labels or positions: loops reported, not judged")
        return
    truth = revisits(trav.images, how, args.radius, args.tolerance)
    pr = precision_recall(cands, truth, limits, conf.sequence)
    key, value = threshold(conf)
    here = at_threshold(pr["curve"], value, key)
    if conf.gate == "stream":
        rule = "the stream's gate"
    elif conf.sequence > 1:  # loops_conf gives sequences a similarity floor
        rule = f">= {conf.min_inliers} inliers, sequence similarity >= {conf.min_similarity:g}"
    else:
        rule = f">= {conf.min_inliers} inliers"
    if pr["with_revisit"] == 0:  # nothing to find: precision and recall are undefined, not 1 and 0
        print(
            f"judged by {how}: none of the {pr['queries']} frames judged revisits a place, so precision and "
            f"recall are undefined; {sum(bool(c.loop) for c in cands)} loop(s) reported, none of them right"
        )
    else:
        print(
            f"judged by {how}: {pr['with_revisit']} of {pr['queries']} frames revisit a place; at "
            f"{rule} precision {here['precision']:.3f}, recall {here['recall']:.3f}; "
            f"recall at 100% precision {pr['recall_at_100_precision']:.3f}"
        )
    out = args.out.with_name(args.out.stem + "_pr.json")
    out.write_text(json.dumps({"truth": how, "at_min_inliers": here, **pr}, indent=2))
    print(f"precision-recall curve -> {out}")
    if args.plot:
        plot(args.plot, trav, cands, pr, conf)


def plot(path: Path, trav, cands, pr, conf) -> None:
    from ..report import _plt, plot_pr

    curve = pr["curve"]
    plot_pr({("loops", conf.verifier): ([p["precision"] for p in curve], [p["recall"] for p in curve])}, path)
    print(f"plot -> {path}")
    if not all(im.lat is not None for im in trav.images):
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    lat = [im.lat for im in trav.images]
    lon = [im.lon for im in trav.images]
    ax.plot(lon, lat, "-", color="0.6", lw=1, label="traverse")
    for c in cands:
        if c.loop:
            ax.plot([lon[c.query], lon[c.match]], [lat[c.query], lat[c.match]], "-", color="C3", lw=0.8)
    ax.plot([], [], "-", color="C3", label=f"loops (>= {conf.min_inliers} inliers)")
    ax.set(xlabel="longitude", ylabel="latitude", title="traverse and its loop closures")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    fig.tight_layout()
    where = path.with_name(path.stem + "_map.png")
    fig.savefig(where, dpi=100)
    plt.close(fig)
    print(f"traverse with its loops -> {where}")
