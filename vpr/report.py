"""Evaluation report files: markdown table, recall@N and PR plots, thumbnails of the worst failures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def markdown_table(report: dict) -> str:
    ns = list(report["results"][0]["recall"]) if report["results"] else []
    head = (
        "| method | stage | " + " | ".join(f"R@{n}" for n in ns) + " | AUC-PR | R@100%P | p50 ms | p95 ms |"
    )
    rows = [head, "|" + "---|" * (len(ns) + 6)]
    for r in report["results"]:
        rows.append(
            f"| {r['method']} | {r['stage']} | "
            + " | ".join(f"{r['recall'][n] * 100:.1f}" for n in ns)
            + f" | {r['auc_pr']:.3f} | {r['recall_at_100p']:.3f} | {r['latency_ms']['p50']:.0f} | "
            f"{r['latency_ms']['p95']:.0f} |"
        )
    notes = (
        f"\n{report['num_queries']} queries ({report['num_queries_without_positives']} without positives, "
        f"excluded), ground truth by {report['ground_truth']}"
        + (f" (radius {report['radius_m']:g} m)" if report["ground_truth"] == "radius" else "")
        + f", shortlist {report['shortlist']}, index {report['index_version']}.\n"
    )
    size = report.get("database_images")
    trivial = [n for n in ns if size is not None and int(n) >= size]
    if trivial:
        notes += (
            f"R@{', R@'.join(trivial)}: N is at least the database size ({size} images), so every query "
            "with a positive is found by construction.\n"
        )
    pose = report.get("pose")
    if pose:
        notes += (
            f"\nposes ({pose['localized']} of {pose['queries']} queries localized): median position error "
            f"{pose['median_position']:.3f} model units (the model's own scale), rotation {pose['median_rotation_deg']:.2f} deg; under "
            + ", ".join(
                f"{k.replace('/', ' m, ')} deg: {100 * pose[k]:.1f}%" for k in ("0.25/2", "0.5/5", "5/10")
            )
            + f"; p50 {pose['latency_ms']['p50']:.0f} ms\n"
        )
    return "\n".join(rows) + "\n" + notes


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


STAGE_STYLE = {"exact": ":", "ann": "--", "rerank": "-", "sequence": "-."}
STAGE_MARKER = {"exact": "s", "ann": "o", "rerank": "^", "sequence": "D"}


def _style(method: str, stage: str, methods: list[str]) -> dict:
    """One colour per method, one line style and marker per stage: every curve is told apart."""
    colour = f"C{methods.index(method) % 10}"
    return {"color": colour, "linestyle": STAGE_STYLE.get(stage, "-"), "marker": STAGE_MARKER.get(stage, "o")}


def plot_recall(report: dict, path: Path) -> None:
    """recall@N of every method, after the search (ann) and after re-ranking: a colour per method, a
    line style per stage (markers offset a little, so equal curves stay visible)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    rows = [r for r in report["results"] if r["stage"] != "exact"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    ns = [int(n) for n in rows[0]["recall"]] if rows else []
    for i, r in enumerate(rows):
        x = np.arange(len(ns)) + (i - len(rows) / 2) * 0.02
        ax.plot(
            x,
            [r["recall"][str(n)] * 100 for n in ns],
            label=f"{r['method']} / {r['stage']}",
            **_style(r["method"], r["stage"], methods),
        )
    ax.set(xlabel="N", ylabel="recall@N (%)", title=f"{report['queries']}: recall@N", ylim=(0, 101))
    ax.set_xticks(range(len(ns)), [str(n) for n in ns])  # evenly spaced, labelled with N itself
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_pr(curves: dict, path: Path) -> None:
    """curves: (method, stage) -> (precision, recall) as the evaluation computed them; a colour per
    method, a line style per stage."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    methods = list(dict.fromkeys(m for m, _ in curves))
    for (method, stage), (p, r) in curves.items():
        style = _style(method, stage, methods)
        style.pop("marker")
        ax.step(r, p, where="post", label=f"{method} / {stage}", **style)
    ax.set(xlabel="recall", ylabel="precision", title="precision-recall (top-1)", xlim=(0, 1), ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _thumb(path, h: int = 160) -> np.ndarray:
    img = cv2.imread(str(path))
    if img is None:
        return np.zeros((h, h, 3), np.uint8)
    return cv2.resize(img, (max(1, int(img.shape[1] * h / img.shape[0])), h))


def failure_thumbnails(folder: Path, run, positives, qims, index, n: int = 8) -> None:
    """Query | wrong top-1 | a true positive, for the n most confident wrong answers."""
    folder.mkdir(parents=True, exist_ok=True)
    wrong = [
        q for q, (r, p) in enumerate(zip(run.ranked, positives)) if len(p) and (not len(r) or r[0] not in p)
    ]
    wrong.sort(key=lambda q: -run.confidence[q])
    for k, q in enumerate(wrong[:n]):
        tiles = [_thumb(qims[q].path)]
        if len(run.ranked[q]):
            tiles.append(_thumb(index.row(int(run.ranked[q][0]))["path"]))
        tiles.append(_thumb(index.row(int(positives[q][0]))["path"]))
        strip = np.hstack(tiles)
        cv2.putText(
            strip,
            "query | top-1 (wrong) | a positive",
            (5, 15),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 255, 255),
            1,
            cv2.LINE_AA,
        )
        cv2.imwrite(str(folder / f"{k:02d}_{Path(qims[q].name).stem[:40]}.jpg"), strip)
