"""vpr.options: a query's options from the defaults, the index's recorded ones and the call's, each
checked by name; and what they change in a query without rebuilding anything."""

import json
import re

import pytest

from vpr import config, options
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.errors import ConfigError
from vpr.images import read_image
from vpr.index import Index
from vpr.index.extract import work_key
from vpr.retrieval import Retriever


def test_layers_apply_in_order_and_the_plain_section_is_kept():
    recorded = {"tiebreak": {"margin_sigma": 2.0}, "decisive_ratio": 2.0}
    o = options.resolve(recorded, {"tiebreak": {"margin_sigma": 0.5}})
    assert o.tiebreak["margin_sigma"] == 0.5 and o.decisive_ratio == 2.0  # the call wins, the rest stays
    assert o.tiebreak["candidates"] == options.default_conf["tiebreak"]["candidates"]
    assert o.with_overrides(None) is o and o.with_overrides({}) is o
    assert o.with_overrides({"consistent_m": 10}).consistent_m == 10.0 and o.consistent_m == 50.0
    assert json.loads(json.dumps(o.conf)) == o.conf  # what results.json records


def test_the_old_stream_name_is_accepted_in_the_fusion_weights():
    o = options.resolve({"fusion": {"weights": {"netvlad": 0.7}}})
    assert o.fusion["weights"] == {"learned": 0.7, "bovw": 0.1, "vlad": 0.1, "lite1": 1.0, "lite2": 1.0}
    # and in the query section an index records (`vpr index --set`): one translation for both
    conf = config.resolve("default", {"query": {"fusion": {"weights": {"netvlad": 0.7}}}})
    assert (
        conf["query"]["fusion"]["weights"]["learned"] == 0.7
        and "netvlad" not in conf["query"]["fusion"]["weights"]
    )


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"tiebreak": {"margin_sigma": -1}}, "query.tiebreak.margin_sigma"),
        ({"fusion": {"k": 0}}, "query.fusion.k"),
        ({"bovw_max_postings": -1}, "query.bovw_max_postings must be an integer from 0 to 100000000"),
        ({"fusion": {"weights": {"bovw": -0.1}}}, "query.fusion.weights.bovw"),
        ({"fusion": {"weights": {"sift": 1}}}, "unknown query key 'sift'"),
        ({"decisive": 2}, "unknown query key 'decisive'"),
        ({"verification": {"model": "affine"}}, "unknown geometric model 'affine'"),
        ({"tiebreak": 3}, "query.tiebreak"),
        # the attack pass's 500s and silently accepted nonsense (issue 41): each a one-line ConfigError
        ({"fusion": {"weights": 5}}, "query.fusion.weights must be an object"),
        ({"verification": {"max_iters": "abc"}}, "query.verification.max_iters must be an integer"),
        (
            {"verification": {"max_iters": 30_000_000}},
            "query.verification.max_iters must be an integer from 1 to 10000",
        ),
        ({"verification": {"ratio": "x"}}, "query.verification.ratio must be a number > 0 and <= 1"),
        ({"verification": {"ratio": 1e308}}, "query.verification.ratio must be a number > 0 and <= 1"),
        ({"verification": {"min_inliers": "a"}}, "query.verification.min_inliers must be an integer"),
        ({"verification": {"min_inliers": None}}, "query.verification.min_inliers must be an integer"),
        ({"verification": {"min_inliers": 1.5}}, "query.verification.min_inliers must be an integer"),
        ({"verification": {"confidence": -1}}, "query.verification.confidence must be a number > 0"),
        ({"verification": {"model": ["x"]}}, "unknown geometric model ['x']"),
        ({"verification": 5}, "query.verification must be an object"),
        ({"pose": {"threshold_px": 1e308}}, "query.pose.threshold_px must be a number > 0 and <= 100"),
        ({"pose": {"threshold_px": -1}}, "query.pose.threshold_px must be a number > 0"),
        ({"pose": {"threshold_px": "x"}}, "query.pose.threshold_px must be a number > 0"),
        ({"pose": {"iterations": 300_000}}, "query.pose.iterations must be an integer from 1 to 10000"),
        ({"tiebreak": {"candidates": 10_000}}, "query.tiebreak.candidates must be an integer from 2 to 50"),
    ],
)
def test_a_bad_option_is_refused_by_name(bad, message):
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        options.resolve(bad)


HUGE = 10**400  # issue 54: a 401-digit integer in any numeric option answered 500 (OverflowError)


@pytest.mark.parametrize(
    "key",
    [k for k, (_, what) in options.RULES.items() if what.startswith("a number")] + ["fusion.weights.bovw"],
)
def test_an_integer_of_any_size_is_refused_in_one_short_line(key):
    bad = HUGE
    for part in reversed(key.split(".")):
        bad = {part: bad}
    with pytest.raises(ConfigError, match="^" + re.escape(f"query.{key} must be a number")) as err:
        options.resolve(bad)
    assert len(str(err.value)) < 200 and "\n" not in str(err.value)


def test_fusion_weights_that_are_all_zero_are_refused():
    zero = {name: 0 for name in options.default_conf["fusion"]["weights"]}
    with pytest.raises(ConfigError, match="query.fusion.weights are all 0"):
        options.resolve({"fusion": {"weights": zero}})


def test_nesting_depth_is_measured_without_recursion():
    deep = []
    for _ in range(5000):
        deep = [deep]
    assert options.depth(deep) == options.MAX_DEPTH + 1  # stops counting past the limit
    assert options.depth({"a": {"b": [1]}}) == 3 and options.depth(5) == 0


def test_the_verification_mode_auto_is_resolved_from_the_index():
    assert options.resolve(index_facts=(100, True)).verification.mode == "descriptors"
    assert options.resolve(index_facts=(65536, True)).verification.mode == "words"


def test_query_options_enter_no_extraction_key_and_old_sections_read_the_new_way():
    a = config.resolve("default")
    b = config.resolve("default", {"query": {"tiebreak": {"margin_sigma": 3.0}}})
    assert work_key(a, None) == work_key(b, None)  # another margin re-extracts nothing
    assert work_key(a, None) != work_key(config.resolve("default", {"xfeat": {"max_keypoints": 512}}), None)
    old = {k: v for k, v in a.items() if k not in ("learned", "xfeat", "query")}
    old |= {"global": {"enabled": True, "colour": True}}
    old |= {
        "tiebreak": {
            "enabled": True,
            "long_side": 640,
            "max_keypoints": 1024,
            "candidates": 4,
            "margin_sigma": 0.75,
            "min_inliers": 12,
        }
    }
    up = config.upgrade(old)
    assert {k: up["learned"][k] for k in ("enabled", "colour")} == {"enabled": True, "colour": True}
    assert up["learned"]["factory"] == old["vlad"]["factory"]  # VLAD's faiss options built both then
    assert "global" not in up and "tiebreak" not in up
    assert up["xfeat"] == {"enabled": True, "long_side": 640, "max_keypoints": 1024}
    assert up["query"]["tiebreak"] == {
        "enabled": True,
        "candidates": 4,
        "margin_sigma": 0.75,
        "min_inliers": 12,
        "evidence": "displacement",  # what the old rule did not record: today's defaults
        "window": 0.05,
        "fits": 3,
        "ratio": 1.2,
        "overlap": True,
    }
    # the manifest's renames are the overrides' (config.canonical): a recorded query section that weighs
    # the learned stream by its old name reads the new one, as a call's options would
    named = {**a, "query": {**a["query"], "fusion": {**a["query"]["fusion"], "weights": {"netvlad": 0.7}}}}
    assert config.upgrade(named)["query"]["fusion"]["weights"] == {"learned": 0.7}
    assert config.upgrade(a) == a  # a current manifest reads as written


def test_a_calls_options_change_its_query_only(city_index, city):
    """The tie-break runs per call with the call's options; the retriever's own stay as they were."""
    with Index.load(city_index) as index:
        r = Retriever(index)
        qf, _ = r.encode(read_image(load_dataset(city).queries[5].path))
        found = r.shortlist(qf, "fused", 20)
        # nothing verified (0 candidates), so nothing is decisive and the tie-break decides
        wide = r.rerank(qf, found, 0, options={"tiebreak": {"margin_sigma": 50.0}})
        off = r.rerank(qf, found, 0, options={"tiebreak": {"enabled": False}})
        assert all(m.xfeat_inliers is not None for m in wide.matches[:5]) and wide.tiebreak_ms > 0
        assert all(m.xfeat_inliers is None for m in off.matches) and off.tiebreak_ms == 0
        assert r.options.tiebreak["margin_sigma"] == options.default_conf["tiebreak"]["margin_sigma"]
        # the fusion weights reorder fused candidates without a rebuild
        only_learned = r.shortlist(qf, "fused", 20, options={"fusion": {"weights": {"bovw": 0, "vlad": 0}}})
        learned = r.shortlist(qf, "learned", 20)
        assert only_learned.positions.tolist() == learned.positions.tolist()


def test_recorded_defaults_per_call_overrides_and_their_record_in_results(index_copy, city, tmp_path, capsys):
    from vpr.index import store

    manifest = store.current_version(index_copy) / "manifest.json"
    data = json.loads(manifest.read_text())
    data["config"]["query"]["decisive_ratio"] = 3.0  # as `vpr index --set '{"query": ...}'` records it
    manifest.write_text(json.dumps(data))
    with Index.load(index_copy) as index:
        assert Retriever(index).options.decisive_ratio == 3.0
    out = tmp_path / "eval"
    args = ["eval", str(index_copy), str(city), "--out", str(out), "--limit", "3", "--methods", "learned"]
    assert cli([*args, "--set", '{"query": {"consistent_m": 20}}', "--verify-mode", "descriptors"]) == 0
    recorded = json.loads((out / "results.json").read_text())["query_options"]
    assert recorded["decisive_ratio"] == 3.0 and recorded["consistent_m"] == 20
    assert recorded["verification"]["mode"] == "descriptors"
    q = str(load_dataset(city).queries[0].path)
    capsys.readouterr()
    assert cli(["query", str(index_copy), q, "--set", '{"query": {"tiebreak": {"margin_sigma": -1}}}']) == 2
    assert "query.tiebreak.margin_sigma must be" in capsys.readouterr().err
    assert cli(["query", str(index_copy), q, "--set", '{"tiebreak": {}}']) == 2
    assert 'query options go under "query"' in capsys.readouterr().err


@pytest.mark.parametrize("method", ["learned", "netvlad"])
def test_the_learned_method_under_its_name_and_its_old_one(city_index, city, capsys, method):
    q = str(load_dataset(city).queries[6].path)
    assert cli(["query", str(city_index), q, "--method", method, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["matches"][0]["id"] == 6 and out["timings_ms"]["learned"] > 0


def _paths(conf: dict, prefix=()) -> list[tuple]:
    out = []
    for k, v in conf.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out += _paths(v, (*prefix, k))
    return out


def test_any_value_at_any_option_is_resolved_or_one_config_error():
    """Property test over the whole options tree (what the service's `options` field reaches): a value of
    any JSON type at any key, known or not, is either accepted or a one-line ConfigError; never another
    exception (a 500 in the service)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from vpr.options import default_conf as conf0
    from vpr.options import resolve

    leaf = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(min_value=-(10**401), max_value=10**401),  # past a float's range: issue 54
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=5),
    )
    value = st.recursive(
        leaf,
        lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
        max_leaves=6,
    )
    paths = st.sampled_from(_paths(conf0) + [("nope",), ("verification", "nope")])

    def nest(path, v):
        for k in reversed(path):
            v = {k: v}
        return v

    @given(st.lists(st.tuples(paths, value), min_size=1, max_size=3))
    @settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
    def run(items):
        for path, v in items:
            try:
                resolve(nest(path, v))
            except ConfigError as exc:
                assert "\n" not in str(exc) and str(exc)

    run()
