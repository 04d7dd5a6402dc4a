"""vpr.report: the markdown table's notes and the recall plot."""

from vpr.report import markdown_table, plot_recall


def _report(database_images: int) -> dict:
    row = {"auc_pr": 0.5, "recall_at_100p": 0.2, "latency_ms": {"p50": 10.0, "p95": 12.0}}
    results = [
        {"method": m, "stage": s, "recall": {"1": 0.5, "5": 0.9, "10": 1.0, "20": 1.0}, **row}
        for m in ("vlad", "fused")
        for s in ("exact", "ann", "rerank")
    ]
    return {
        "results": results,
        "num_queries": 10,
        "num_queries_without_positives": 0,
        "ground_truth": "place",
        "radius_m": 25.0,
        "shortlist": 50,
        "index_version": "v0001",
        "database_images": database_images,
        "queries": "demo",
    }


def test_recall_at_n_beyond_the_database_size_is_flagged():
    assert "R@10, R@20: N is at least the database size (10 images)" in markdown_table(_report(10))
    assert "database size" not in markdown_table(_report(1000))


def test_the_recall_plot_has_a_line_per_method_and_stage_on_evenly_spaced_n(tmp_path, monkeypatch):
    import matplotlib.axes

    seen = []
    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(
        matplotlib.axes.Axes, "plot", lambda ax, *a, **k: seen.append((a, k)) or real(ax, *a, **k)
    )
    plot_recall(_report(10), tmp_path / "r.png")
    assert [k["label"] for _, k in seen] == ["vlad / ann", "vlad / rerank", "fused / ann", "fused / rerank"]
    assert [round(x) for x in seen[0][0][0]] == [0, 1, 2, 3] and (tmp_path / "r.png").stat().st_size > 5000
    assert seen[0][1]["color"] == seen[1][1]["color"] and seen[0][1]["linestyle"] != seen[1][1]["linestyle"]


def test_every_curve_has_its_own_colour_and_style():
    """12 curves in 10 colours read ambiguously: a colour per method, a line style per stage."""
    from vpr.report import _style

    methods = ["bovw", "vlad", "learned", "fused"]
    styles = {
        (m, s): tuple(_style(m, s, methods).values()) for m in methods for s in ("exact", "ann", "rerank")
    }
    assert len(set(styles.values())) == 12
    assert len({v[0] for v in styles.values()}) == 4 and len({v[1] for v in styles.values()}) == 3
