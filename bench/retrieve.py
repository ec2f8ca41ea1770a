"""Retrieval top-k: curiosity.service.serving.gallery.build_index's ANN (IVF) index against brute
force (the exact inner-product index it builds below `ann_threshold`), on synthetic
clustered unit vectors.

Data: `clusters` random centres (N(0, 1) per dimension); each vector is a centre plus N(0, spread^2)
noise per dimension, L2-normalized (spread 1: a member's cosine to another member of its cluster
~0.5, to other clusters ~0 +- 1/sqrt(dim)). Queries are fresh draws from the same distribution,
not in the gallery. Exact answers come from the flat index. Latency is per single query (what
/retrieve does), median over the queries; brute force on fewer queries (it is slow). Settings
(threshold, nprobe, recall) are the service's defaults unless overridden: by default nprobe is
tuned at build on the gallery's own vectors (curiosity.service.serving.gallery.tune_nprobe), so the
recall reported here, on fresh queries, checks that tuning too.

    python bench/retrieve.py                   # 1M x 512 and 100K x 2048 (cpu preset fc7)
    python bench/retrieve.py --paper           # also 100K x 4096 (paper preset fc7)
    python bench/retrieve.py --cases 200000x512 --nprobe 8
Prints a table, then one JSON object of the figures as the last line."""

from __future__ import annotations

import argparse
import gc
import time

import faiss
import numpy as np

# puts the repo on sys.path
from common import emit, fmt_table, median, peak_rss_gb, rss_gb  # noqa: E402

from curiosity.service.config import Settings
from curiosity.service.serving.gallery import build_index


def clustered(
    n: int, dim: int, centres: np.ndarray, spread: float, seed: int, chunk: int = 65536
) -> np.ndarray:
    """(n, dim) float32 unit vectors, generated in chunks (no float64 temporaries)."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, dim), np.float32)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        block = out[s:e]
        rng.standard_normal((e - s, dim), dtype=np.float32, out=block)
        block *= spread
        block += centres[rng.integers(0, len(centres), e - s)]
        block /= np.linalg.norm(block, axis=1, keepdims=True)
    return out


DEFAULT_THREADS = faiss.omp_get_max_threads()


def per_query(index, queries: np.ndarray, k: int, threads: int) -> tuple[list[float], np.ndarray]:
    """Latency of each single-query search (s) with `threads` OpenMP threads, and the ids found."""
    times, ids = [], np.empty((len(queries), k), np.int64)
    faiss.omp_set_num_threads(threads)
    try:
        for i, q in enumerate(queries):
            t0 = time.perf_counter()
            _, found = index.search(q[None], k)
            times.append(time.perf_counter() - t0)
            ids[i] = found[0]
    finally:
        faiss.omp_set_num_threads(DEFAULT_THREADS)
    return times, ids


THREADS = sorted({1, DEFAULT_THREADS})


def recall_at_k(found: np.ndarray, exact: np.ndarray) -> float:
    return float(np.mean([len(set(f[f >= 0]) & set(e)) / len(e) for f, e in zip(found, exact)]))


def run_case(n: int, dim: int, a, settings: Settings) -> dict:
    rng = np.random.default_rng(a.seed)
    clusters = a.clusters or max(1, n // 100)
    centres = rng.standard_normal((clusters, dim), dtype=np.float32)
    t0 = time.perf_counter()
    x = clustered(n, dim, centres, a.spread, a.seed + 1)
    queries = clustered(a.queries, dim, centres, a.spread, a.seed + 2)
    gen_s = time.perf_counter() - t0
    threshold, nprobe = a.ann_threshold or settings.ann_threshold, a.nprobe or settings.ann_nprobe
    target = a.recall or settings.ann_recall
    if n < threshold:
        raise SystemExit(
            f"{n} vectors is below ann_threshold {threshold}: build_index would not build an IVF"
        )

    # brute force: the exact index build_index makes below the threshold
    base_rss = rss_gb()
    t0 = time.perf_counter()
    flat = build_index(x, ann_threshold=n + 1, nprobe=nprobe)
    flat_build_s = time.perf_counter() - t0
    flat_mem = rss_gb() - base_rss
    assert isinstance(flat, faiss.IndexFlatIP), type(flat)
    t0 = time.perf_counter()
    _, exact = flat.search(queries, a.k)  # the exact answers, in one batch
    exact_batch_s = time.perf_counter() - t0
    # faiss's default (one OpenMP thread per core) vs one thread: on a busy machine the threaded
    # single-query scan can be many times slower (threads wait on preempted peers), so the
    # baseline is the faster of the two, and both are reported
    bf = {t: per_query(flat, queries[: a.brute_queries], a.k, t) for t in THREADS}
    bf_ids = bf[THREADS[0]][1]
    del flat
    gc.collect()

    # the ANN index
    base_rss = rss_gb()
    t0, c0 = time.perf_counter(), time.process_time()
    ivf = build_index(x, ann_threshold=threshold, nprobe=nprobe, recall=target)
    ivf_build_s, ivf_build_cpu = time.perf_counter() - t0, time.process_time() - c0
    ivf_mem = rss_gb() - base_rss
    ivf_kind = type(ivf).__name__
    an = {
        t: [per_query(ivf, queries, a.k, t) for _ in range(2)] for t in THREADS
    }  # two passes each
    ann_ids = an[DEFAULT_THREADS][0][1]
    t0 = time.perf_counter()
    ivf.search(queries, a.k)
    ann_batch_s = time.perf_counter() - t0
    index_gb = (ivf.ntotal * (dim * 4 + 8) + ivf.nlist * dim * 4) / 1e9
    nlist, tuned_nprobe = ivf.nlist, ivf.nprobe
    del ivf, x
    gc.collect()

    bf_ms = {t: median(v[0]) * 1e3 for t, v in bf.items()}
    ann_ms = {t: min(median(p[0]) for p in v) * 1e3 for t, v in an.items()}
    bf_best, ann_best = min(bf_ms.values()), min(ann_ms.values())
    recall = recall_at_k(ann_ids, exact)
    return {
        "n": n,
        "dim": dim,
        "clusters": clusters,
        "spread": a.spread,
        "k": a.k,
        "queries": a.queries,
        "brute_queries": a.brute_queries,
        "index": ivf_kind,
        "nlist": nlist,
        "nprobe": tuned_nprobe,
        "nprobe_tuned": not nprobe,
        "recall_target": target,
        "brute_ms": round(bf_best, 3),
        "ann_ms": round(ann_best, 4),
        "speedup": round(bf_best / ann_best, 1),
        "brute_ms_by_omp_threads": {t: round(v, 3) for t, v in bf_ms.items()},
        "ann_ms_by_omp_threads": {t: round(v, 4) for t, v in ann_ms.items()},
        "speedup_at_default_threads": round(bf_ms[DEFAULT_THREADS] / ann_ms[DEFAULT_THREADS], 1),
        "recall_at_k": round(recall, 4),
        "brute_recall_check": round(recall_at_k(bf_ids, exact[: a.brute_queries]), 4),
        "brute_batch_ms_per_query": round(exact_batch_s / a.queries * 1e3, 3),
        "ann_batch_ms_per_query": round(ann_batch_s / a.queries * 1e3, 4),
        "gen_s": round(gen_s, 1),
        "flat_build_s": round(flat_build_s, 2),
        "ivf_build_s": round(ivf_build_s, 1),
        "ivf_build_cpu_s": round(ivf_build_cpu, 1),
        "vectors_gb": round(n * dim * 4 / 1e9, 3),
        "flat_rss_gb": round(flat_mem, 2),
        "ivf_rss_gb": round(ivf_mem, 2),
        "ivf_index_gb": round(index_gb, 3),
        "targets_met": {
            "speedup_ge_100x": bf_best / ann_best >= 100,
            "recall_ge_0.95": recall >= 0.95,
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--cases", default="1000000x512,100000x2048", help="comma-separated NxDIM")
    ap.add_argument("--paper", action="store_true", help="add 100000x4096 (paper fc7)")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--queries", type=int, default=200, help="ANN queries (recall, latency)")
    ap.add_argument(
        "--brute-queries", type=int, default=20, help="single brute-force queries timed"
    )
    ap.add_argument("--clusters", type=int, default=0, help="0: n / 100")
    ap.add_argument("--spread", type=float, default=1.0, help="per-dimension noise around a centre")
    ap.add_argument(
        "--nprobe", type=int, default=0, help="0: the service setting (0 there: tuned at build)"
    )
    ap.add_argument(
        "--recall",
        type=float,
        default=0.0,
        help="recall the tuning aims at; 0: the service setting",
    )
    ap.add_argument("--ann-threshold", type=int, default=0, help="0: the service setting")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cases = [tuple(int(v) for v in c.lower().split("x")) for c in a.cases.split(",") if c]
    if a.paper:
        cases.append((100_000, 4096))
    settings = Settings()
    t_start = time.perf_counter()
    results = []
    for n, dim in cases:
        r = run_case(n, dim, a, settings)
        results.append(r)
        print(
            f"# {n}x{dim}: built IVF in {r['ivf_build_s']} s ({r['ivf_build_cpu_s']} CPU s), "
            f"{r['ann_ms']} ms/query, recall {r['recall_at_k']}",
            flush=True,
        )
    header = [
        "case",
        "nlist",
        "nprobe",
        "brute ms",
        "ivf ms",
        "speedup",
        "brute ms/thr",
        "ivf ms/thr",
        f"recall@{a.k}",
        "ivf build s",
        "flat build s",
        "index GB",
        "ivf RSS GB",
    ]
    rows = [
        [
            f"{r['n']}x{r['dim']}",
            r["nlist"],
            r["nprobe"],
            r["brute_ms"],
            r["ann_ms"],
            r["speedup"],
            " ".join(f"{t}:{v}" for t, v in r["brute_ms_by_omp_threads"].items()),
            " ".join(f"{t}:{v}" for t, v in r["ann_ms_by_omp_threads"].items()),
            r["recall_at_k"],
            r["ivf_build_s"],
            r["flat_build_s"],
            r["ivf_index_gb"],
            r["ivf_rss_gb"],
        ]
        for r in results
    ]
    print(fmt_table(header, rows))
    print(
        f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} OpenMP threads; peak RSS "
        f"{peak_rss_gb():.2f} GB; total {time.perf_counter() - t_start:.0f} s"
    )
    emit(
        {
            "bench": "retrieve",
            "faiss": faiss.__version__,
            "omp_threads": faiss.omp_get_max_threads(),
            "peak_rss_gb": round(peak_rss_gb(), 2),
            "total_s": round(time.perf_counter() - t_start, 1),
            "cases": results,
            "targets_met": all(all(r["targets_met"].values()) for r in results),
        }
    )


if __name__ == "__main__":
    main()
