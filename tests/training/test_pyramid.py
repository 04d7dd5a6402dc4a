"""training.pyramid: fine-tuning the default descriptor helps on places it never saw, export, provenance."""

import json

import numpy as np
import pytest

from vpr import config
from vpr.cli import main as cli
from vpr.datasets import load_dataset
from vpr.datasets.synth import SynthConfig
from vpr.datasets.synth import main as synth_main
from vpr.evaluation import main as evaluate
from vpr.index import Index, build

torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")

HARD = {"viewpoint": 2.5, "appearance": 2.0}  # strong viewpoint and appearance change


@pytest.fixture(scope="module")
def cities(tmp_path_factory):
    """(training city, held-out city): other places, the same kind of change between the two sides."""
    root = tmp_path_factory.mktemp("cities")
    train = synth_main(SynthConfig(places=120, seed=31, **HARD), root / "train")
    held = synth_main(SynthConfig(places=60, seed=32, **HARD), root / "held")
    return train, held


@pytest.fixture(scope="module")
def tuned(cities, tmp_path_factory):
    """(run, exported model) of `vpr train` with its defaults (4 epochs) on the training city, exported
    with --force: its validation stretch has 24 queries, where a gain of 3-5 answers is not beyond chance
    for the export gate (a sign test); the gain is measured on the held-out city instead."""
    run = tmp_path_factory.mktemp("tuned")
    assert cli(["train", "--db", str(cities[0]), "--out", str(run), "--epochs", "4"]) == 0
    model = run / "model.onnx"
    assert cli(["export", str(run), "--out", str(model), "--force"]) == 0
    return run, model


def _learned_recall(held, model, out):
    conf = config.resolve("default", {"xfeat": {"enabled": False}})
    build.main(conf, load_dataset(held), out / "idx", model=model)
    report = evaluate(
        out / "idx",
        load_dataset(held),
        out / "eval",
        methods=("learned",),
        recall_values=(1, 5),
        rerank=False,
    )
    row = next(r for r in report["results"] if r["stage"] == "exact")
    return row["recall"], out / "idx"


def test_fine_tuning_improves_recall_on_places_it_never_saw(cities, tuned, tmp_path):
    run, model = tuned
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    untrained, _ = _learned_recall(cities[1], None, tmp_path / "a")
    trained, idx = _learned_recall(cities[1], model, tmp_path / "b")
    assert trained["1"] >= untrained["1"] + 0.05, (trained, untrained)
    assert trained["5"] >= untrained["5"], (trained, untrained)
    # validation said so too, beside the untrained default (epoch 0 is the default itself)
    state = json.loads((run / "state.json").read_text())
    assert state["history"][0]["val_recall@1"] == state["untrained"]["recall@1"]
    assert state["best"]["epoch"] > 0 and state["best"]["recall@1"] > state["untrained"]["recall@1"]
    # the index records where its model came from
    with Index.load(idx) as index:
        about = index.manifest["model"]
        assert about["name"] == "lite0-gem-pyramid-v1-finetuned" and about["trained"]
        prov = about["provenance"]
        assert prov["training_set"] == load_dataset(cities[0]).name and prov["epochs"] == 4
        # the whitening fitted on the training pairs validated better than the best epoch alone: kept,
        # and what the model reports is the whitened model's validation
        white = state["whitening"]
        assert white["kept"] and white["recall@1"] > state["best"]["recall@1"] and white["pairs"] > 0
        assert white["shrinkage"] in (0.5, 1.0, 2.0, 4.0) and len(white["tried"]) == 4
        assert prov["training_images"] == 240 and prov["validation"]["recall@1"] == white["recall@1"]
        assert prov["whitening"]["shrinkage"] == white["shrinkage"] and "hits" not in prov["whitening"]
        assert prov["options"]["head"] == "pyramid" and "validation:" in prov["split"]
        assert index.learned.head is not None and index.learned.dim == 1920
        # the model's stream weighs in fused by its evidence: its validation odds over the default's
        u, w = state["untrained"]["recall@1"], white["recall@1"]
        odds = (w / (1 - w)) / (u / (1 - u))
        assert index.learned.meta["fusion_weight"] == pytest.approx(min(odds, 10.0), abs=1e-3)
        assert index.learned.meta["fusion_weight"] > 1.0
        assert index.conf["query"]["fusion"]["weights"]["learned"] == index.learned.meta["fusion_weight"]
    # and the evaluator refuses queries the model was trained on, as for any trained model
    assert cli(["eval", str(idx), str(cities[0]), "--out", str(tmp_path / "e"), "--limit", "3"]) == 2


def test_the_onnx_model_with_its_head_gives_the_torch_descriptors(cities, tuned):
    from safetensors.torch import load_file

    from training.cells import encoder_for
    from training.pyramid import PyramidHead
    from vpr.head import whiten
    from vpr.images import read_image
    from vpr.learned import LearnedEncoder

    run, model = tuned
    ds = load_dataset(cities[1])
    images = [read_image(im.path) for im in ds.queries[:4]]
    plain = encoder_for(ds)
    head = PyramidHead(plain.parts)
    head.load_state_dict(load_file(run / "best.safetensors"))
    cells = [plain.cells(img) for img in images]
    expected = head([torch.from_numpy(np.stack([c[i] for c in cells])) for i in range(3)]).detach().numpy()
    with np.load(run / "whitening.npz") as z:  # the run's whitening, kept (the test above)
        expected = whiten(expected, z["mean"], z["proj"])
    np.testing.assert_allclose(LearnedEncoder(model)(images), expected, atol=1e-5)
    assert not np.allclose(plain(images), expected, atol=1e-3)  # the head changed the descriptor
    # the cells' and parts' weights were learned (moved from 1), so the match above covers them too
    cell_weights, part_weights = head.weights()
    assert max(float(np.abs(w - 1).max()) for w in [*cell_weights, part_weights]) > 1e-3
    # a checkpoint of a version before they were learned loads, with every weight 1
    older = PyramidHead(plain.parts)
    older.load_state_dict({k: v for k, v in head.state_dict().items() if "logits" not in k})
    assert all(np.array_equal(w, np.ones_like(w)) for w in [*older.weights()[0], older.weights()[1]])


def test_resume_continues_from_the_last_epoch_without_extracting_again(cities, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "--db", str(cities[0]), "--out", str(run), "--epochs", "1"]) == 0
    assert "descriptor cells" in capsys.readouterr().err
    assert cli(["train", "--db", str(cities[0]), "--out", str(run), "--epochs", "2"]) == 0
    err = capsys.readouterr().err
    assert "resuming from" in err and "at epoch 1" in err and "descriptor cells" not in err
    state = json.loads((run / "state.json").read_text())
    assert [h["epoch"] for h in state["history"]] == [0, 1, 2] and state["epoch"] == 2
    assert "epoch 2: loss" in err and "(untrained default " in err


def test_export_refuses_a_model_no_better_than_the_default(cities, tmp_path, capsys):
    run = tmp_path / "run"
    opts = json.dumps({"lr": 1e-12})  # learns nothing: the best epoch stays the untrained default
    assert cli(["train", "--db", str(cities[0]), "--out", str(run), "--epochs", "1", "--set", opts]) == 0
    assert "NOT better than the untrained default" in capsys.readouterr().err
    state = json.loads((run / "state.json").read_text())
    u = state["untrained"]
    assert cli(["export", str(run), "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err.splitlines()[-1]
    assert f"is no better than the untrained default's {u['recall@1']:.3f}" in err and "--force" in err
    assert not (tmp_path / "m.onnx").exists()
    assert cli(["export", str(run), "--out", str(tmp_path / "m.onnx"), "--force"]) == 0


def test_a_set_too_small_to_train_on_is_refused_saying_how_much_is_needed(city, tmp_path, capsys):
    ds = tmp_path / "few.csv"
    rows = load_dataset(city).database[:12]
    ds.write_text(
        "path,lat,lon\n" + "".join(f"{im.path},{im.lat},{im.lon}\n" for im in rows if im.lat is not None)
    )
    assert cli(["train", "--db", str(ds), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.splitlines()[-1]
    assert "too small to train on" in err and "needs 20" in err and "places along the route" in err


def test_the_export_gate_asks_for_a_gain_beyond_chance_query_by_query():
    """A best epoch chosen on the validation queries beats the default there by a query or two by chance
    alone (what let a worse NetVLAD head through): the gate wants a sign test p < 0.15 on the queries
    one model gets right and the other wrong, and says both counts when it refuses."""
    from training.gate import describe_gate, gate

    def state(trained, default, epoch=3):
        r1 = lambda h: sum(h) / len(h)
        best = {"epoch": epoch, "recall@1": r1(trained), "recall@5": 1.0, "hits": trained}
        return {"best": best, "untrained": {"recall@1": r1(default), "recall@5": 1.0, "hits": default}}

    default = [1] * 30 + [0] * 30
    two_better = [1] * 32 + [0] * 28  # R@1 0.533 against 0.500: the old rule passed it
    g = gate(state(two_better, default))
    assert (g["fixed"], g["broken"], g["passed"]) == (2, 0, False) and g["p"] == 0.25
    churn = [0] * 10 + [1] * 20 + [1] * 16 + [0] * 14  # 16 fixed, 10 broken: more right, not beyond chance
    assert not gate(state(churn, default))["passed"]
    clear = [1] * 30 + [1] * 8 + [0] * 22  # 8 fixed, none broken: p = 1/256
    g = gate(state(clear, default))
    assert g["passed"] and g["p"] == round(0.5**8, 4)
    assert (
        "answers 8 validation queries right that the default got wrong and 0 the other way"
        in describe_gate(g)
    )
    assert not gate(state(clear, default, epoch=0))["passed"]  # epoch 0 is the default itself
    old = state(clear, default)  # a run of an older version: no per-query answers, judged by R@1
    del old["best"]["hits"], old["untrained"]["hits"]
    assert gate(old)["passed"] and gate(old)["p"] is None


def _history(run):
    state = json.loads((run / "state.json").read_text())
    return [{k: v for k, v in h.items() if k != "seconds"} for h in state["history"]], state["best"]


def test_a_resumed_run_repeats_the_uninterrupted_one_epoch_for_epoch(cities, tmp_path):
    """The epoch's query order and the miner's sampling come from the seed and the epoch's number, and
    the miner's hardest negatives and Adam's moments are kept with the checkpoint: stopping after epoch 1
    and resuming gives the same losses, validation recalls, best epoch and weights as never stopping."""
    from safetensors.torch import load_file

    whole, halves = tmp_path / "whole", tmp_path / "halves"
    assert cli(["train", "--db", str(cities[0]), "--out", str(whole), "--epochs", "3"]) == 0
    assert cli(["train", "--db", str(cities[0]), "--out", str(halves), "--epochs", "1"]) == 0
    assert (halves / "miner.json").is_file()
    assert cli(["train", "--db", str(cities[0]), "--out", str(halves), "--epochs", "3"]) == 0
    (h_whole, b_whole), (h_halves, b_halves) = _history(whole), _history(halves)
    assert len(h_whole) == 4 and h_whole == h_halves and b_whole == b_halves
    a, b = load_file(whole / "best.safetensors"), load_file(halves / "best.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_an_interrupted_cell_extraction_keeps_what_it_computed(cities, tmp_path, monkeypatch, vpr_log):
    """Killed while caching the descriptor cells, a run finds the images it had done (saved every
    CELLS_SAVED_EVERY) and computes only the rest; the result equals an uninterrupted extraction."""
    from training import cells as pyramid

    ds = load_dataset(cities[0])
    paths = [im.path for im in ds.database[:10]]
    enc = pyramid.encoder_for(ds)
    monkeypatch.setattr(pyramid, "CELLS_SAVED_EVERY", 4)
    real, calls = enc.cells, []

    def dies_at_seven(img):
        if len(calls) == 6:
            raise KeyboardInterrupt
        calls.append(1)
        return real(img)

    enc.cells = dies_at_seven
    with pytest.raises(KeyboardInterrupt):
        pyramid.cell_cache(paths, enc, tmp_path / "cells.npz")
    assert not (tmp_path / "cells.npz").exists() and (tmp_path / ".cells.npz.partial.npz").is_file()
    calls.clear()
    enc.cells = lambda img: calls.append(1) or real(img)
    got = pyramid.cell_cache(paths, enc, tmp_path / "cells.npz")
    assert len(calls) == 6  # images 5-10: the first 4 were saved before the interruption
    assert "4 of 10 images from an interrupted run" in vpr_log.text
    assert not (tmp_path / ".cells.npz.partial.npz").exists()
    enc.cells = real
    clean = pyramid.cell_cache(paths, enc, tmp_path / "clean.npz")
    assert all(np.array_equal(g, c) for g, c in zip(got, clean))


@pytest.fixture(scope="module")
def one_epoch(cities, tmp_path_factory):
    """A run folder after one epoch of `vpr train` on the training city."""
    run = tmp_path_factory.mktemp("one-epoch") / "run"
    assert cli(["train", "--db", str(cities[0]), "--out", str(run), "--epochs", "1"]) == 0
    return run


@pytest.mark.parametrize(
    "name, damage, message",
    [
        ("state.json", b"\xff\x00 not json", "state.json: unreadable"),
        ("state.json", "epoch -1", "field 'epoch' must be 0 or more, got -1"),
        ("optimizer.pt", b"garbage", "optimizer.pt: not this run's optimiser state"),
        ("miner.json", b"[1, 2", "miner.json: unreadable"),
        ("miner.json", b'{"3": [[1], "x"]}', "miner.json: unreadable"),
        ("cells.npz", "truncated", None),
    ],
)
def test_resuming_a_damaged_run_is_one_line_or_recomputes_a_cache(
    cities, one_epoch, tmp_path, capsys, name, damage, message
):
    """Issue 54 item 6: a garbage state.json, epoch -1, a garbage optimizer.pt or miner.json ended the
    resume in a traceback; a truncated cell cache (a cache: computed again) too."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(one_epoch, run)
    path = run / name
    if damage == "epoch -1":
        state = json.loads(path.read_text())
        path.write_text(json.dumps({**state, "epoch": -1}))
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        path.write_bytes(damage)
    capsys.readouterr()
    code = cli(["train", "--db", str(cities[0]), "--out", str(run), "--epochs", "2"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if message is None:
        assert code == 0 and "unreadable" in err and "computing its cells again" in err
        assert json.loads((run / "state.json").read_text())["epoch"] == 2
    else:
        assert code == 2 and message in err.strip().splitlines()[-1] and str(run) in err, err
