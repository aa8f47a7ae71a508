"""Descriptor search speed at database scale (agplace.retrieval.DescriptorIndex): exact flat search against
IVF (and optionally HNSW) over N random unit descriptors, in one process. Writes JSON.

    OMP_NUM_THREADS=1 python benchmarks/search.py [--n 1000000] [--dim 256] [--queries 1000] [--single 200]
        [--k 10] [--noise 0.5] [--nprobe P] [--sweep 16 32 128] [--hnsw] [--threads 1]
        [--out benchmarks/results/search.json]

Data (seeded): N database descriptors drawn uniformly on the unit sphere in D dimensions, and Q queries
that are noisy copies of Q distinct database rows (row + noise * g / sqrt(D), g standard normal,
re-normalised; noise 0.5 leaves a cosine of ~0.89 to the source row, far above any other row's), so every
query has a meaningful exact nearest neighbour. The exact top-k is the flat index's batch search.

Reported per index: build time (s) and the memory it adds (RSS after minus before, and the rise of the RSS
high-water mark during the build: k-means and copies are transient), ms/query at batch 1 (flat: the first
``--single`` queries one at a time, they take ~0.1 s each at 1M; IVF and HNSW: all Q) and at batch Q, the
fraction of queries whose top-1 is the exact top-1, recall@k of the exact top-k, results missing (-1).
IVF is run at its default nprobe and at each ``--sweep`` value (batch 1). The speed-ups divide the flat
index's ms/query by the approximate one's, same batch, same process. The flat index is freed before the
approximate ones are built, so their memory rises are their own.

``--hnsw`` adds HNSW (M 32, efConstruction 40, efSearch 64 by default: the library's defaults); its build
is slow (8 s at 20k here, expected to take tens of minutes at 1M on 2 cores; not run at 1M), hence off by
default. The load average is
recorded before and after: on a shared machine wall times are only comparable between runs with similar
loads.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np
import torch
from proc_memory import reset_high_water, status_kib

from agplace.retrieval import DescriptorIndex
from agplace.retrieval.index import HNSW_EF_CONSTRUCTION, HNSW_EF_SEARCH, HNSW_M, faiss

CHUNK = 100_000  # database rows generated at once


def unit_rows(x: np.ndarray) -> np.ndarray:
    """x [N, D] scaled in place to unit rows."""
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def make_data(n: int, dim: int, nq: int, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(database float32 [n, dim] unit rows, queries float32 [nq, dim] unit rows, source row of each query [nq])."""
    rng = np.random.default_rng(seed)
    db = np.empty((n, dim), np.float32)
    for s in range(0, n, CHUNK):
        db[s:s + CHUNK] = unit_rows(rng.standard_normal((min(CHUNK, n - s), dim), dtype=np.float32))
    src = rng.choice(n, nq, replace=False)
    q = db[src] + noise / math.sqrt(dim) * rng.standard_normal((nq, dim), dtype=np.float32)
    return db, unit_rows(q), src


def build(make) -> tuple[object, dict]:
    """(index, {"build_s", "rss_added_mib", "peak_rise_mib"}) of one index built by make()."""
    hwm_ok = reset_high_water()
    rss0 = status_kib("VmRSS")
    t0 = time.perf_counter()
    ix = make()
    seconds = time.perf_counter() - t0
    rss1, peak = status_kib("VmRSS"), status_kib("VmHWM")
    out = {"build_s": round(seconds, 2)}
    if rss0 is not None and rss1 is not None:
        out["rss_added_mib"] = round((rss1 - rss0) / 1024, 1)
        if hwm_ok and peak is not None:
            out["peak_rise_mib"] = round((peak - rss0) / 1024, 1)
    return ix, out


def batch1(ix, q: np.ndarray, k: int) -> tuple[dict, np.ndarray]:
    """Queries one at a time: ({"ms_per_query", "median_ms", "queries"}, indices [len(q), k])."""
    ix.search(q[:1], k)  # warm-up
    times, idx = [], []
    for i in range(len(q)):
        t0 = time.perf_counter()
        _, row = ix.search(q[i:i + 1], k)
        times.append(time.perf_counter() - t0)
        idx.append(row)
    t = 1e3 * np.asarray(times)
    return {"ms_per_query": round(float(t.mean()), 4), "median_ms": round(float(np.median(t)), 4),
            "queries": len(q)}, np.concatenate(idx)


def batched(ix, q: np.ndarray, k: int) -> tuple[dict, np.ndarray]:
    """All queries in one call: ({"ms_per_query", "batch", "seconds"}, indices [len(q), k])."""
    ix.search(q[:1], k)
    t0 = time.perf_counter()
    _, idx = ix.search(q, k)
    s = time.perf_counter() - t0
    return {"ms_per_query": round(1e3 * s / len(q), 4), "batch": len(q), "seconds": round(s, 3)}, idx


def quality(idx: np.ndarray, exact: np.ndarray) -> dict:
    """Agreement of a ranking idx [Q, k] with the exact one [Q, k]."""
    k = exact.shape[1]
    found = np.mean([len(np.intersect1d(a[a >= 0], e)) / k for a, e in zip(idx, exact)])
    return {"top1_equals_exact": round(float((idx[:, 0] == exact[:, 0]).mean()), 4),
            f"recall_at_{k}_of_exact_top{k}": round(float(found), 4),
            "queries_with_missing": int((idx < 0).any(axis=1).sum())}


def approximate(name: str, make, q: np.ndarray, k: int, exact: np.ndarray, flat: dict,
                sweep: list[int] | None = None) -> dict:
    """Build, time and score one approximate index; the flat index's timings give the speed-ups."""
    print(f"[{name}] building", flush=True)
    ix, mem = build(make)
    print(f"[{name}] {ix.params()} built in {mem['build_s']} s", flush=True)
    b1, idx1 = batch1(ix, q, k)
    bq, idxq = batched(ix, q, k)
    out = {"params": ix.params(), **mem, "batch_1": b1, f"batch_{len(q)}": bq, **quality(idx1, exact),
           "batch_results_equal_single": bool((idx1 == idxq).all()),
           "speedup_vs_flat_batch_1": round(flat["batch_1"]["ms_per_query"] / b1["ms_per_query"], 1),
           "speedup_vs_flat_batch_1_medians": round(flat["batch_1"]["median_ms"] / b1["median_ms"], 1),
           f"speedup_vs_flat_batch_{len(q)}": round(flat[f"batch_{len(q)}"]["ms_per_query"] / bq["ms_per_query"], 1)}
    print(f"[{name}] batch 1: {b1['ms_per_query']} ms/query, top-1 = exact on {out['top1_equals_exact']:.1%}, "
          f"{out['speedup_vs_flat_batch_1']}x flat", flush=True)
    if sweep:
        default = ix.nprobe
        out["nprobe_sweep"] = []
        for p in sweep:
            ix.set_nprobe(p)
            b, idx = batch1(ix, q, k)
            out["nprobe_sweep"].append({"nprobe": ix.nprobe, "batch_1_ms_per_query": b["ms_per_query"],
                                        **quality(idx, exact),
                                        "speedup_vs_flat_batch_1": round(flat["batch_1"]["ms_per_query"]
                                                                         / b["ms_per_query"], 1)})
            print(f"[{name}] nprobe {ix.nprobe}: {b['ms_per_query']} ms/query, "
                  f"top-1 = exact on {out['nprobe_sweep'][-1]['top1_equals_exact']:.1%}", flush=True)
        ix.set_nprobe(default)
    del ix
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000, help="database descriptors (default: %(default)s)")
    ap.add_argument("--dim", type=int, default=256, help="descriptor width (default: %(default)s)")
    ap.add_argument("--queries", type=int, default=1000, help="queries, also the large batch (default: %(default)s)")
    ap.add_argument("--single", type=int, default=200,
                    help="flat batch-1 timing: the first this many queries one at a time (default: %(default)s)")
    ap.add_argument("--k", type=int, default=10, help="neighbours per query (default: %(default)s)")
    ap.add_argument("--noise", type=float, default=0.5, help="query noise norm before re-normalising "
                                                              "(default: %(default)s)")
    ap.add_argument("--nprobe", type=int, default=None, help="IVF lists visited (default: the library's)")
    ap.add_argument("--sweep", type=int, nargs="*", default=[16, 32, 128], help="further IVF nprobe values timed "
                                                                                 "at batch 1 (default: %(default)s)")
    ap.add_argument("--hnsw", action="store_true", help="also build and time HNSW (slow to build at 1M)")
    ap.add_argument("--hnsw-m", type=int, default=HNSW_M)
    ap.add_argument("--ef-construction", type=int, default=HNSW_EF_CONSTRUCTION)
    ap.add_argument("--ef-search", type=int, default=HNSW_EF_SEARCH)
    ap.add_argument("--threads", type=int, default=1, help="faiss (OpenMP) and torch threads (default: 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/search.json")
    args = ap.parse_args()
    if faiss is None:
        raise SystemExit("benchmarks/search.py needs faiss (pip install faiss-cpu)")
    if not 1 <= args.single <= args.queries <= args.n:
        raise SystemExit("need 1 <= --single <= --queries <= --n")
    faiss.omp_set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    db, q, src = make_data(args.n, args.dim, args.queries, args.noise, args.seed)
    data_s = time.perf_counter() - t0
    print(f"data: {args.n} x {args.dim} database, {args.queries} queries in {data_s:.1f} s", flush=True)

    ix, mem = build(lambda: DescriptorIndex(db, "flat", "faiss"))
    b1, idx1 = batch1(ix, q[:args.single], args.k)
    bq, exact = batched(ix, q, args.k)
    flat = {"params": ix.params(), **mem, "batch_1": {**b1, "note": f"the first {args.single} queries, one "
                                                                     "at a time"},
            f"batch_{args.queries}": bq,
            "batch_1_top1_equals_batch_top1": round(float((idx1[:, 0] == exact[:args.single, 0]).mean()), 4),
            "exact_top1_is_source_row": round(float((exact[:, 0] == src).mean()), 4)}
    print(f"[flat] batch 1: {b1['ms_per_query']} ms/query; batch {args.queries}: {bq['ms_per_query']} ms/query; "
          f"exact top-1 = source row on {flat['exact_top1_is_source_row']:.1%}", flush=True)
    del ix

    results = {"flat": flat}
    results["ivf"] = approximate("ivf", lambda: DescriptorIndex(db, "ivf", "faiss", nprobe=args.nprobe,
                                                                seed=args.seed),
                                 q, args.k, exact, flat, sweep=args.sweep)
    if args.hnsw:
        results["hnsw"] = approximate("hnsw", lambda: DescriptorIndex(
            db, "hnsw", "faiss", hnsw_m=args.hnsw_m, ef_construction=args.ef_construction, ef_search=args.ef_search),
            q, args.k, exact, flat)
    result = {
        "what": "agplace.retrieval.DescriptorIndex on random unit descriptors, queries = noisy database rows",
        "n": args.n, "dim": args.dim, "queries": args.queries, "k": args.k, "noise": args.noise, "seed": args.seed,
        "database_mib": round(db.nbytes / 2**20, 1), "data_s": round(data_s, 1),
        "threads": args.threads, "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
        "cpu_count": os.cpu_count(), "load_average_before": load0, "load_average_after": os.getloadavg(),
        "python": platform.python_version(), "numpy": np.__version__, "faiss": faiss.__version__,
        "machine": platform.machine(), "results": results,
        "memory": "rss_added_mib: VmRSS after the build minus before; peak_rise_mib: VmHWM (reset before the "
                  "build) minus VmRSS before",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
