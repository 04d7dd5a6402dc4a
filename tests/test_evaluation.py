"""vpr.evaluation: recall on real sets, queries without positives."""

import json

from tests.helpers import check_outputs, shared
from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.index import build


def test_eval_on_gardens_point_day_night(tmp_path):
    data = shared("gardens_point_sample")
    build.main(config.resolve("default"), load_dataset(data), tmp_path / "idx")
    assert cli(["eval", str(tmp_path / "idx"), str(data), "--out", str(tmp_path / "eval")]) == 0
    report = check_outputs(tmp_path / "eval", 10)
    assert report["ground_truth"] == "place"
    assert list((tmp_path / "eval" / "failures").glob("*.jpg"))  # night queries do fail


def test_eval_counts_queries_without_positives(city_index, city, tmp_path):
    far = tmp_path / "far.csv"
    q = sorted((city / "images" / "test" / "queries").glob("*.jpg"))
    far.write_text("path,lat,lon\n" + f"{q[0]},10.0,10.0\n{q[1]},55.7047,13.1910\n")
    assert cli(["eval", str(city_index), str(far), "--out", str(tmp_path / "e"), "--methods", "vlad"]) == 0
    report = json.loads((tmp_path / "e" / "results.json").read_text())
    assert report["num_queries"] == 2 and report["num_queries_without_positives"] == 1


def test_real_sets_reach_the_targets_with_the_default_index(tmp_path):
    """With `vpr index` defaults: fordham_places R@1 >= 16/17; gardens_point_sample R@1 >= 0.6, which only
    the XFeat tie-break among the learned descriptor's near-ties reaches (0.5 before re-ranking)."""
    from vpr import config
    from vpr.datasets import load_dataset
    from vpr.evaluation import main as evaluate
    from vpr.index import build

    targets = {"fordham_places": ("manifest.csv", 16 / 17, "1"), "gardens_point_sample": ("", 0.6, "1")}
    for name, (manifest, target, n) in targets.items():
        ds = load_dataset(shared(name) / manifest, None if manifest else "places")
        build.main(config.resolve("default"), ds, tmp_path / name)
        report = evaluate(tmp_path / name, ds, tmp_path / f"{name}.eval", recall_values=(1, 5))
        got = {(r["method"], r["stage"]): r["recall"][n] for r in report["results"]}
        assert got[("fused", "rerank")] >= target - 1e-9, (name, got)
        assert got[("fused", "rerank")] >= got[("fused", "ann")]  # re-ranking never lowers it
    assert got[("fused", "rerank")] > got[("fused", "ann")]  # on gardens it is what reaches the target


def test_eval_on_a_living_index_finds_positives_only_among_alive_images(index_copy, city, tmp_path):
    """Removing a query's only positive makes it a query without positives (not a miss), and the counts
    say how many images are alive and how many removed."""
    from vpr.evaluation import main as evaluate
    from vpr.index import Index

    ds = load_dataset(city)
    ds.queries = ds.queries[:8]
    before = evaluate(index_copy, ds, tmp_path / "before", methods=("fused",))
    assert before["num_queries_without_positives"] == 0 and before["database_images"] == 40
    with Index.load(index_copy) as index:
        assert index.remove(3)  # query 3's own place (the city's places are 40 m apart: its only positive)
    after = evaluate(index_copy, ds, tmp_path / "after", methods=("fused",))
    assert after["database_images"] == 39 and after["removed_images"] == 1
    assert after["num_queries_without_positives"] == 1
    r1 = {(r["method"], r["stage"]): r["recall"]["1"] for r in after["results"]}
    assert r1[("fused", "rerank")] == 1.0  # the 7 queries with a positive; query 3 is not scored a miss
