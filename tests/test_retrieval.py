"""vpr.retrieval: the query pipeline, fusion, answers independent of top_k."""

import numpy as np
import pytest

from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.images import read_gray
from vpr.index import Index
from vpr.options import resolve
from vpr.retrieval import Retriever


def test_round_trip_and_query(city_index, city):
    index = Index.load(city_index)
    ds = load_dataset(city)
    retriever = Retriever(index)

    res = retriever.query(read_gray(ds.queries[12].path), method="fused", top_k=5)
    assert res.matches[0].id == 12 and res.matches[0].inliers >= 30
    assert res.estimate is not None and res.estimate.confidence > 0.5
    assert abs(res.estimate.lat - ds.queries[12].lat) < 2e-4


def test_zero_keypoint_query_answers_empty(city_index):
    retriever = Retriever(Index.load(city_index))
    blank = np.full((480, 640), 127, np.uint8)
    for method in ("bovw", "vlad"):
        res = retriever.query(blank, method=method)
        assert res.matches == [] and res.estimate is None and res.num_keypoints == 0
    # the learned descriptor needs no keypoints: candidates, but nothing verifies, so no position
    res = retriever.query(blank, method="fused")
    assert len(res.matches) == 10 and res.estimate is None and res.num_keypoints == 0


def test_fused_answer_does_not_depend_on_how_many_results_are_asked_for(city_index, city):
    from vpr.datasets import load_dataset
    from vpr.images import read_image
    from vpr.index import Index
    from vpr.retrieval import Retriever

    r = Retriever(Index.load(city_index))
    for q in load_dataset(city).queries[:8]:
        qf, _ = r.encode(read_image(q.path))
        ten = r.shortlist(qf, "fused", 10).positions.tolist()
        assert r.shortlist(qf, "fused", 1).positions.tolist() == ten[:1]
        assert r.shortlist(qf, "fused", 50).positions.tolist()[:10] == ten  # the re-ranking path's depth


@pytest.mark.parametrize("method", ["learned", "netvlad"])
def test_learned_on_an_index_without_it(classic_index, city, capsys, method):
    q = min((city / "images" / "test" / "queries").glob("*.jpg"))
    assert cli(["query", str(classic_index), str(q), "--method", method]) == 2
    assert "this index has no learned descriptors (it was built with --no-cnn)" in capsys.readouterr().err


def test_verification_stops_at_its_time_budget(city_index, city):
    index = Index.load(city_index)
    gray = read_gray(load_dataset(city).queries[3].path)
    unbounded = Retriever(index).query(gray, top_k=10, shortlist=10)
    assert all(m.inliers is not None for m in unbounded.matches)
    # with no time left nothing is verified: the retrieval order stands and no position is claimed
    res = Retriever(index, time_budget_ms=0.0).query(gray, top_k=10, shortlist=10)
    plain = Retriever(index).query(gray, top_k=10, rerank=False)
    assert all(m.inliers is None for m in res.matches) and res.estimate is None
    assert [m.id for m in res.matches] == [m.id for m in plain.matches]


def test_fused_order_does_not_depend_on_the_shortlist_depth_beyond_the_fusion():
    """The bug was depth = max(k, fusion depth): a shortlist of 200 fused 200-deep streams and reordered the
    top. Every stream is fused query.fusion.depth deep whatever k; deeper candidates only follow."""
    from vpr.index.describe import QueryFeatures
    from vpr.options import default_conf
    from vpr.retrieval import Retriever

    rng = np.random.default_rng(3)
    n = 1000
    order = {kind: rng.permutation(n) for kind in ("bovw", "vlad", "learned")}

    def ranked(kind, k):
        pos = order[kind][:k]
        return np.linspace(1, 0.5, len(pos)).astype(np.float32), pos

    class FakeIndex:  # streams that answer prefixes of fixed rankings, as a real search does
        def __len__(self):
            return n

        def bovw_search(self, words, k, prior=None, max_postings=0):
            return ranked("bovw", k)

        def global_search(self, kind, v, k, stage="ann", prior=None):
            return ranked(kind, k)

    r = Retriever.__new__(Retriever)
    r.index, r.options = FakeIndex(), resolve()
    qf = QueryFeatures(
        np.zeros((3, 4)), np.zeros((3, 128)), np.zeros(3), np.zeros(8), {"learned": np.zeros(8)}
    )
    fused = {k: r.shortlist(qf, "fused", k).positions for k in (5, 50, 100, 200, 500)}
    base = fused[5]
    for k, pos in fused.items():
        assert pos[:5].tolist() == base.tolist() and len(pos) == k
        assert len(set(pos.tolist())) == k  # no candidate twice
    whole = r.shortlist(qf, "fused", 500)
    fusion_len = len(
        set(np.concatenate([order[m][: default_conf["fusion"]["depth"]] for m in order]).tolist())
    )
    assert whole.positions[:200].tolist() == fused[200].tolist()
    # beyond what the fusion ranks: the learned stream's next candidates, scored below every fused one
    tail = whole.positions[fusion_len:]
    learned_rank = {p: i for i, p in enumerate(order["learned"].tolist())}
    assert [learned_rank[p] for p in tail.tolist()] == sorted(learned_rank[p] for p in tail.tolist())
    assert whole.scores[fusion_len:].max() < whole.scores[:fusion_len].min()


def test_the_fusion_weights_let_the_local_streams_break_only_the_learned_streams_near_ties():
    """With the learned stream (weight 1, k 10) and BoVW and VLAD (0.1 each): both local streams ranking a
    candidate first lift it over the learned top-1 from the learned rank 3, never from rank 4 on."""
    from vpr.index.describe import QueryFeatures
    from vpr.retrieval import Retriever

    def fused_top(learned_rank: int, with_learned: bool = True) -> int:
        target, others = 99, list(range(50))
        learned = others[: learned_rank - 1] + [target] + others[learned_rank - 1 :]
        lists = {"learned": learned, "bovw": [target, *range(100, 140)], "vlad": [target, *range(140, 180)]}

        class FakeIndex:
            def __len__(self):
                return 200

            def bovw_search(self, words, k, prior=None, max_postings=0):
                return np.ones(k, np.float32), np.array(lists["bovw"][:k])

            def global_search(self, kind, v, k, stage="ann", prior=None):
                return np.ones(k, np.float32), np.array(lists[kind][:k])

        r = Retriever.__new__(Retriever)
        r.index, r.options = FakeIndex(), resolve()
        learned = {"learned": np.zeros(8)} if with_learned else {}
        qf = QueryFeatures(np.zeros((3, 4)), np.zeros((3, 128)), np.zeros(3), np.zeros(8), learned)
        return int(r.shortlist(qf, "fused", 5).positions[0])

    assert fused_top(2) == 99 and fused_top(3) == 99  # a near-tie of the learned stream: broken
    assert fused_top(4) == 0 and fused_top(10) == 0  # clearly behind in the learned stream: it stays behind
    assert fused_top(40, with_learned=False) == 99  # without the learned stream BoVW and VLAD decide alone


def test_fused_top5_on_a_real_index_is_the_same_for_every_depth(city_index, city, capsys):
    """`vpr query --method fused --no-rerank`: the same top-5 for --top-k 5 and 50 and --shortlist 50-500."""
    import json

    q = str(load_dataset(city).queries[11].path)
    tops = []
    for extra in (
        ["--top-k", "5"],
        ["--top-k", "50"],
        *(["--top-k", "5", "--shortlist", s] for s in ("50", "100", "200", "500")),
    ):
        assert cli(["query", str(city_index), q, "--method", "fused", "--no-rerank", "--json", *extra]) == 0
        tops.append([m["id"] for m in json.loads(capsys.readouterr().out)["matches"][:5]])
    assert all(t == tops[0] for t in tops) and tops[0][0] == 11


def test_a_bad_blas_thread_count_is_a_one_line_error(monkeypatch):
    from vpr.errors import ConfigError
    from vpr.runtime import _query_blas

    monkeypatch.setenv("VPR_QUERY_BLAS_THREADS", "two")
    with pytest.raises(ConfigError, match=r"^VPR_QUERY_BLAS_THREADS must be an integer .*got 'two'$"):
        _query_blas.__wrapped__()  # the uncached function: the setting is read once per process
