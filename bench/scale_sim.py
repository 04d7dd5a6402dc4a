"""`python -m bench.run scale --simulate 100000,300000,1000000`: a million images on one machine.

Extracting 1M real images takes ~10 core-hours here, so the database side is simulated from real
per-image data: a real index (`vpr index`) of the 250-place city's database and 2,000 augmented
distractors cut from another rendered city (bench.scale_images), then, per size N, a version of N images
written in the index's own format: the real 2,250 as indexed, and N - 2,250 simulated distractors, each a
perturbed copy of a random real distractor:

- global descriptors (learned, VLAD): l2n(v_s + a (v_t - v_u)), s, t, u random real distractors: the
  perturbation stays in the span of real descriptors; a is set so that a copy's cosine to its source is
  the median cosine of a real distractor to its nearest other real distractor (printed);
- local features: the source's keypoints jittered by 1 px and its visual words, a fifth of them redrawn
  from the real corpus's word frequencies (posting lists keep the real Zipf shape);
- positions: 50 km from the city, so a distractor is never a positive.

Then the stages that do not extract are run for real: the inverted file (streamed in chunks, the same
arrays `vpr index` writes), faiss training and adding (vpr.ann, the index's factory), the image table,
checksums and publishing; the index is served by a real `vpr serve` and asked the city's 250 real
queries. XFeat features are not simulated (74 KB an image: 74 GB at 1M, above this disk), so the
tie-break is off at every size (the real base is indexed without them), and local features are
word-only (`store_descriptors: false`), as a user at that scale would index.

Reported per size: bytes on disk, build seconds per stage, the service's RSS (heap = anonymous, page
cache = file-backed), HTTP query p50/p95 per stage, in-process p50/p95 of the learned ANN, VLAD ANN and
the BoVW walk (every posting list, and only those of at most `bovw_max_postings` images, the default),
and R@1 of the real queries with each walk.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import faiss
import numpy as np
from tqdm import tqdm

from vpr import ann, config
from vpr.bovw import MAX_TF, idf_of, tf_weight
from vpr.datasets import load_dataset
from vpr.evaluation import memory_report
from vpr.images import read_image
from vpr.index import Index, build, store
from vpr.index.write import version_manifest
from vpr.options import default_conf
from vpr.rerank import PairCache
from vpr.retrieval import Retriever
from vpr.search import stored
from vpr.vlad import l2n

from .scale_images import CITY, POOL, _distractors, _manifest, _serve_and_query, hit
from .speed import _city, _pcts

REAL_DISTRACTORS = 2000
REDRAWN_WORDS = 0.2
CHUNK = 20_000
CONF = {"local": {"store_descriptors": False}, "xfeat": {"enabled": False}}


def base_index(work: Path) -> tuple[Path, object]:
    """The real index (cached) of the city's database and REAL_DISTRACTORS augmented distractors, and the
    city dataset (its queries are the real queries)."""
    city = load_dataset(_city(*CITY, work))
    pool = load_dataset(_city(*POOL, work))
    distractors = _distractors(
        [im.path for im in pool.database + pool.queries], REAL_DISTRACTORS, work / "distractors"
    )
    idx = work / "sim_base.idx"
    if not (idx / "CURRENT").is_file():
        manifest = _manifest(city.database, distractors, work / "sim_base.csv")
        build.main(config.resolve("default", CONF), load_dataset(manifest), idx)
    return idx, city


def _spread(x: np.ndarray, rng) -> tuple[float, float]:
    """(a, the target cosine): the median cosine of a real vector to its nearest other one, and the
    perturbation scale a that gives a copy that cosine to its source."""
    sims = x @ x.T
    np.fill_diagonal(sims, -np.inf)
    target = float(np.median(sims.max(1)))
    lo, hi = 0.0, 4.0
    s, t, u = (rng.integers(0, len(x), 2000) for _ in range(3))
    for _ in range(30):
        a = (lo + hi) / 2
        cos = float(np.median(np.sum(l2n(x[s] + a * (x[t] - x[u])) * x[s], 1)))
        lo, hi = (a, hi) if cos > target else (lo, a)
    return (lo + hi) / 2, target


def simulate(base: Index, n: int, out: Path, real: np.ndarray, seed: int = 0) -> dict:
    """Write a version of n images (the base's, then copies of its images at positions real, perturbed)
    into a new index at out; returns the seconds per stage and the calibration."""
    rng = np.random.default_rng(seed)
    clock, t0 = {}, time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal t0
        clock[stage] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()

    src_dir, n0 = base.dir, base.num_base
    rows0 = base.rows(list(range(n0)))
    source = rng.choice(real, n - n0)
    staging = store.staging_dir(out)
    shutil.copytree(src_dir / "vocab", staging / "vocab")
    calibration = {}
    for kind in base.kinds:
        folder = staging / stored(kind)
        folder.mkdir()
        for extra in ("model.onnx", "encoder.json"):
            if (src_dir / stored(kind) / extra).is_file():
                shutil.copyfile(src_dir / stored(kind) / extra, folder / extra)
        x0 = np.asarray(base.vectors(kind, np.arange(n0)), np.float32)
        a, target = _spread(x0[real], rng)
        calibration[kind] = {"scale": round(a, 3), "copy_to_source_cosine": round(target, 3)}
        arr = np.lib.format.open_memmap(folder / "vectors.npy", "w+", np.float32, (n, x0.shape[1]))
        arr[:n0] = x0
        for i in range(0, n - n0, CHUNK):
            s = source[i : i + CHUNK]
            t, u = rng.choice(real, len(s)), rng.choice(real, len(s))
            arr[n0 + i : n0 + i + len(s)] = l2n(x0[s] + a * (x0[t] - x0[u]))
        arr.flush()
        del arr
    lap("global descriptors")
    offsets, words = _local(base, staging / "local", source, rng)
    lap("local features")
    if base.conf["bovw"]["stop_fraction"] > 0:
        raise SystemExit("the simulation writes the inverted file of stop_fraction 0 (the default) only")
    _inverted_file(staging / "bovw", words, offsets, len(base.ivf.idf), base.conf["bovw"]["sqrt_tf"])
    lap("inverted file")
    store.write_images_db(staging / "images.sqlite", _rows(rows0, source, n))
    lap("image table")
    for kind in base.kinds:
        x = np.load(staging / stored(kind) / "vectors.npy", mmap_mode="r")
        faiss.write_index(ann.build(x, "auto", "auto"), str(staging / stored(kind) / "ann.faiss"))
        lap(f"faiss {kind}")
    counts = {
        "images": n,
        "skipped": 0,
        "keypoints": int(offsets[-1]),
        "bovw_words": len(base.ivf.idf),
        "vlad_dim": int(base.manifest["counts"]["vlad_dim"]),
    }
    manifest = version_manifest(
        base.conf,
        counts,
        {"name": "faiss"},
        dataset=base.manifest.get("dataset"),
        learned_from=base.manifest.get("learned_from"),
        next_id=n,
        folded_seq=0,
        build_seconds=dict(clock),
        simulated={"from": str(base.root), "real_images": n0, "seed": seed, "calibration": calibration},
    )
    store.publish(out, staging, manifest)
    lap("checksums + publish")
    return {"build_s": clock, "calibration": calibration}


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The concatenated ranges starts[i]:starts[i]+lengths[i]."""
    total = int(lengths.sum())
    return np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + np.arange(total)


def _local(base: Index, folder: Path, source: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """local/{offsets,kpts,words}.npy of the base's images then the copies of source (keypoints jittered
    1 px, REDRAWN_WORDS of the words redrawn from the corpus frequencies); (offsets, words memmap)."""
    folder.mkdir()
    off0 = np.asarray(base.local.kpts.offsets, np.int64)
    kp0, w0 = np.asarray(base.local.kpts.rows), np.asarray(base.local.words.rows)
    lens0 = np.diff(off0)
    offsets = np.concatenate([[0], np.cumsum(np.concatenate([lens0, lens0[source]]))]).astype(np.int64)
    store.save_array(folder / "offsets.npy", offsets)
    kpts = np.lib.format.open_memmap(folder / "kpts.npy", "w+", kp0.dtype, (int(offsets[-1]), kp0.shape[1]))
    words = np.lib.format.open_memmap(folder / "words.npy", "w+", w0.dtype, (int(offsets[-1]),))
    kpts[: off0[-1]], words[: off0[-1]] = kp0, w0
    cdf = np.cumsum(np.bincount(w0, minlength=len(base.ivf.idf)) / len(w0))
    n0 = len(lens0)
    for i in tqdm(range(0, len(source), CHUNK), desc="local features", unit="chunk"):
        s = source[i : i + CHUNK]
        rows = _ranges(off0[s], lens0[s])
        k = kp0[rows].copy()
        k[:, :2] += rng.normal(0, 1, (len(k), 2)).astype(k.dtype)
        w = w0[rows].copy()
        redraw = rng.random(len(w)) < REDRAWN_WORDS
        w[redraw] = np.minimum(np.searchsorted(cdf, rng.random(int(redraw.sum()))), len(cdf) - 1)
        a, b = offsets[n0 + i], offsets[n0 + i + len(s)]
        kpts[a:b], words[a:b] = k, w
    kpts.flush()
    words.flush()
    return offsets, words


def _terms(words, offsets, i: int, j: int, vocab: int):
    """(image, word, count) of images i..j-1, sorted by image then word (bovw.term_counts per image)."""
    w = np.asarray(words[offsets[i] : offsets[j]], np.int64)
    image = np.repeat(np.arange(j - i), np.diff(offsets[i : j + 1]))
    key, counts = np.unique(image * vocab + w, return_counts=True)
    image, w = np.divmod(key, vocab)
    return image + i, w, np.minimum(counts, MAX_TF)


def _inverted_file(folder: Path, words, offsets: np.ndarray, vocab: int, sqrt_tf: bool) -> None:
    """bovw/{ptr,ids,tf,idf,norms}.npy: InvertedFile.build's arrays, in two passes over chunks (document
    frequencies, then postings written in place), never all postings in memory."""
    folder.mkdir()
    n = len(offsets) - 1
    chunks = [(i, min(n, i + CHUNK)) for i in range(0, n, CHUNK)]
    df = np.zeros(vocab, np.int64)
    for i, j in tqdm(chunks, desc="inverted file (1/2)", unit="chunk"):
        df += np.bincount(_terms(words, offsets, i, j, vocab)[1], minlength=vocab)
    idf = idf_of(df, n)
    ptr = np.zeros(vocab + 1, np.int64)
    ptr[1:] = np.cumsum(np.where(idf > 0, df, 0))
    ids = np.lib.format.open_memmap(folder / "ids.npy", "w+", np.int32, (int(ptr[-1]),))
    tf = np.lib.format.open_memmap(folder / "tf.npy", "w+", np.uint8, (int(ptr[-1]),))
    norms = np.zeros(n, np.float32)
    cursor = ptr[:-1].copy()
    for i, j in tqdm(chunks, desc="inverted file (2/2)", unit="chunk"):
        image, w, c = _terms(words, offsets, i, j, vocab)
        keep = idf[w] > 0
        image, w, c = image[keep], w[keep], c[keep]
        weights = tf_weight(c, sqrt_tf) * idf[w]
        norms[i:j] = np.sqrt(np.bincount(image - i, weights=weights**2, minlength=j - i))
        order = np.argsort(w, kind="stable")  # by word, images ascending within a word
        w, image, c = w[order], image[order], c[order]
        per_word = np.bincount(w, minlength=vocab)
        first = np.concatenate([[0], np.cumsum(per_word)[:-1]])
        dest = cursor[w] + np.arange(len(w)) - first[w]
        ids[dest], tf[dest] = image, c
        cursor += per_word
    ids.flush()
    tf.flush()
    for name, arr in (("ptr", ptr), ("idf", idf), ("norms", norms)):
        store.save_array(folder / f"{name}.npy", arr)


def _kept(idx: Path, n: int) -> dict | None:
    """What a kept simulated index of n images (--keep) was built with, or None: simulate it anew. The
    simulation is deterministic (seeded), so a kept one is the index it would write again."""
    try:
        manifest = json.loads((store.current_version(idx) / "manifest.json").read_text())
    except Exception:  # noqa: BLE001 - no index, or not one of ours: build it
        return None
    sim = manifest.get("simulated")
    if manifest["counts"]["images"] != n or not sim or "build_seconds" not in manifest:
        return None
    return {"build_s": manifest["build_seconds"], "calibration": sim["calibration"], "reused": True}


def _rows(rows0: list[dict], source: np.ndarray, n: int):
    """The image table's rows: the base's, then each copy's (its source's path and name, a position
    ~50 km from the city like the real distractors', its own id)."""
    yield from rows0
    lat, lon = rows0[source[0]]["lat"], rows0[source[0]]["lon"]
    for k, s in enumerate(source.tolist()):
        i = len(rows0) + k
        r = rows0[s]
        yield {
            "id": i,
            "path": r["path"],
            "name": f"sim{i:07d}_{r['name']}",
            "lat": lat + 1e-5 * (i % 1000),
            "lon": lon + 1e-5 * (i // 1000),
        }


def _serve(idx: Path, queries, n_queries: int) -> dict:
    """bench.scale_images's real `vpr serve` run (loading checks 15 GB of checksums at 1M: ready_s)."""
    r = _serve_and_query(idx, queries, n_queries, ready_s=900)
    return {
        "ready_s": r["ready_s"],
        "rss_mb": r["rss_detail_mb"],
        "http_ms": r["latency_ms"],
        "recall_at_1_http": r["recall_at_1"],
    }


def _stages(idx: Path, queries) -> dict:
    """In process: p50/p95 of each shortlist stage (learned ANN, VLAD ANN, the BoVW walk of every
    posting list and the default capped one, `bovw_max_postings`), and R@1 of the full query with both
    walks."""
    cap = default_conf["bovw_max_postings"]
    with Index.load(idx, verify=False) as index:
        r = Retriever(index)
        times: dict[str, list[float]] = {
            k: [] for k in ("learned_ann", "vlad_ann", "bovw_walk", "bovw_capped")
        }
        hits: dict[str, list[bool]] = {"walk": [], "capped": []}
        for q in tqdm(queries, desc="stages", unit="q"):
            qf, _ = r.encode(read_image(q.path))
            t0 = time.perf_counter()
            index.global_search("learned", qf.learned, 100)
            t1 = time.perf_counter()
            index.global_search("vlad", qf.vlad, 100)
            t2 = time.perf_counter()
            index.bovw_search(qf.words, 100)
            t3 = time.perf_counter()
            index.bovw_search(qf.words, 100, None, cap)
            t4 = time.perf_counter()
            for k, (a, b) in zip(times, ((t0, t1), (t1, t2), (t2, t3), (t3, t4))):
                times[k].append((b - a) * 1e3)
            cache = PairCache()  # the two walks' shortlists verify each pair once
            for mode, limit in (("walk", 0), ("capped", cap)):
                opts = r.options.with_overrides({"bovw_max_postings": limit})
                found = r.shortlist(qf, "fused", 50, options=opts)
                best = r.rerank(qf, found, 50, cache, "fused", opts).matches[0]
                hits[mode].append(hit(q, best.lat, best.lon))
        lengths = np.diff(np.asarray(index.ivf.ptr))
    return {
        "posting_lengths": {
            "mean": round(float(lengths.mean())),
            "p50": int(np.median(lengths)),
            "max": int(lengths.max()),
        },
        "bovw_max_postings": cap,
        "stages_ms": {k: _pcts(v) for k, v in times.items()},
        "recall_at_1": {k: round(float(np.mean(v)), 3) for k, v in hits.items()},
    }


def bench_scale_sim(args) -> dict:
    work = Path(args.work)
    base_dir, city = base_index(work)
    results = {}
    with Index.load(base_dir) as base:
        rows = base.rows(list(range(base.num_base)))
        lat0 = min(r["lat"] for r in rows)
        real = np.array([i for i, r in enumerate(rows) if r["lat"] > lat0 + 0.2])  # the real distractors
        for n in [int(x) for x in args.simulate.split(",")]:
            if n <= base.num_base:
                raise SystemExit(f"--simulate {n}: the real base alone has {base.num_base} images")
            idx = work / f"sim_{n}.idx"
            built = _kept(idx, n) if args.keep else None
            if built is None:
                shutil.rmtree(idx, ignore_errors=True)
                built = simulate(base, n, idx, real)
            with Index.load(idx, verify=False) as index:
                disk = memory_report(index)
            res = {
                "images": n,
                **built,
                "disk_bytes": disk["index_bytes"],
                "bytes_per_image": disk["bytes_per_image"],
            }
            res |= _serve(idx, city.queries, args.service_queries)
            res |= _stages(idx, city.queries)
            results[n] = res
            print(json.dumps({n: res}), flush=True)
            if not args.keep:
                shutil.rmtree(idx, ignore_errors=True)
    (work / "scale_sim.json").write_text(json.dumps(results, indent=2))
    print(table(results))
    return results


def table(results: dict) -> str:
    head = (
        "| images | disk GB | build s (non-extraction) | ready s | RSS MB heap / page cache | HTTP p50 / p95 ms "
        "| shortlist p50 | learned ANN | VLAD ANN | BoVW walk: every list | capped | R@1 every list / capped |"
    )
    lines = [head, "|---" * 12 + "|"]
    for n, r in results.items():
        rss, st, http = r["rss_mb"]["after_queries"], r["stages_ms"], r["http_ms"]
        lines.append(
            f"| {n:,} | {r['disk_bytes'] / 1e9:.1f} | {sum(r['build_s'].values()):.0f} "
            f"({', '.join(f'{k} {v:g}' for k, v in r['build_s'].items())}) | {r['ready_s']:g} "
            f"| {rss['anon']} / {rss['file']} | {http['total']['p50']} / {http['total']['p95']} "
            f"| {http['shortlist']['p50']} | "
            + " | ".join(
                f"{st[k]['p50']} / {st[k]['p95']}"
                for k in ("learned_ann", "vlad_ann", "bovw_walk", "bovw_capped")
            )
            + f" | {r['recall_at_1']['walk']:.3f} / {r['recall_at_1']['capped']:.3f} |"
        )
    return "\n".join(lines)
