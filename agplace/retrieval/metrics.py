"""Retrieval metrics: recall@K at a distance threshold (the paper's R@1/5/10 at 25 m), R@1%, a one-pass
table over several thresholds, and Oxford-style AR@1 / AR@1% averaged over (query, database) sequence pairs.

A query counts as found at K when one of its top-K database entries lies within ``threshold`` metres.
Queries with no database entry within the threshold cannot be found and are left out of the denominator;
their number is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .index import DescriptorIndex, as_float32, as_numpy, as_xy, check_index, positives, search


@dataclass
class RecallResult:
    """recall[k] in percent; ``queries`` counted, ``without_positive`` left out; first_match_rank per
    query (1-based rank of the first true match within the searched depth, 0 = none / no positive)."""

    recall: dict[int, float]
    queries: int
    without_positive: int
    threshold: float
    first_match_rank: np.ndarray = field(repr=False)


@dataclass
class ThresholdRecall(RecallResult):
    """A :class:`RecallResult` plus ``recall_at_1_percent`` (R@1%, percent) for one threshold."""

    recall_at_1_percent: float


@dataclass
class RecallTable:
    """Recall at several thresholds from one search.

    results[threshold]: :class:`ThresholdRecall`. Per-query arrays: ``topk`` [Nq, depth] database indices
    best first (-1 = missing, approximate indices only), ``top1`` [Nq] (-1 = none), ``top1_distance`` [Nq]
    metres from the query to its top-1 entry, ``nearest_distance`` [Nq] metres to the geographically
    nearest database entry (NaN where undefined).
    """

    ks: tuple[int, ...]
    k_one_percent: int
    depth: int
    database: int
    results: dict[float, ThresholdRecall]
    backend: str
    index: str
    topk: np.ndarray = field(repr=False)
    top1: np.ndarray = field(repr=False)
    top1_distance: np.ndarray = field(repr=False)
    nearest_distance: np.ndarray = field(repr=False)

    @property
    def thresholds(self) -> tuple[float, ...]:
        return tuple(self.results)

    def to_dict(self) -> dict:
        """JSON-serialisable summary (no per-query arrays); undefined recalls are NaN."""
        rows = []
        for t, r in self.results.items():
            row = {"threshold": float(t), **{f"R@{k}": float(v) for k, v in r.recall.items()},
                   "R@1%": float(r.recall_at_1_percent), "queries": int(r.queries),
                   "without_positive": int(r.without_positive)}
            rows.append(row)
        return {"ks": [int(k) for k in self.ks], "k_one_percent": int(self.k_one_percent),
                "depth": int(self.depth), "database": int(self.database), "query_count": len(self.top1),
                "backend": self.backend, "index": self.index, "thresholds": rows}


def _one_percent_k(n_db: int) -> int:
    """K for R@1%: max(1, round(n_db / 100)), halves rounded up."""
    return max(1, math.floor(n_db / 100.0 + 0.5))


def _check_ks(ks) -> tuple[int, ...]:
    ks = tuple(int(k) for k in ks)
    if not ks or any(k < 1 for k in ks):
        raise ValueError(f"ks must be positive, got {ks}")
    return ks


def _check_counts(query_desc, db_desc, query_xy, db_xy) -> None:
    n_q = len(query_xy)
    if len(query_desc) != n_q or len(db_desc) != len(db_xy):
        raise ValueError(f"descriptor/position counts differ: queries {len(query_desc)} vs {n_q}, "
                         f"database {len(db_desc)} vs {len(db_xy)}")


def _first_match_ranks(idx: np.ndarray, pos: list[np.ndarray]) -> np.ndarray:
    """[Nq] 1-based rank of the first entry of idx[i] found in pos[i], 0 = none."""
    ranks = np.zeros(len(pos), dtype=np.int64)
    for i, p in enumerate(pos):
        if len(p):
            hit = np.isin(idx[i], p)
            ranks[i] = int(np.argmax(hit)) + 1 if hit.any() else 0
    return ranks


def _recall(ranks: np.ndarray, counted: int, k: int) -> float:
    found = ((ranks > 0) & (ranks <= k)).sum()
    return float(100.0 * found / counted) if counted else float("nan")


def recall_at_k(query_desc, db_desc, query_xy, db_xy, ks=(1, 5, 10), threshold: float = 25.0,
                backend: str = "auto") -> dict[int, float]:
    """{k: recall in percent} (see :func:`recall_result` for counts and ranks)."""
    return recall_result(query_desc, db_desc, query_xy, db_xy, ks, threshold, backend).recall


def recall_result(query_desc, db_desc, query_xy, db_xy, ks=(1, 5, 10), threshold: float = 25.0,
                  backend: str = "auto", extra_k: int = 0) -> RecallResult:
    """Recall@K at ``threshold`` metres: query_desc [Nq, C], db_desc [Nd, C], query_xy [Nq, 2], db_xy [Nd, 2].

    The search goes to depth max(max(ks), extra_k); first_match_rank is counted within that depth.
    """
    ks = _check_ks(ks)
    _check_counts(query_desc, db_desc, query_xy, db_xy)
    pos = positives(query_xy, db_xy, threshold)
    counted = sum(len(p) > 0 for p in pos)
    idx = search(query_desc, db_desc, max(max(ks), extra_k), backend=backend)
    ranks = _first_match_ranks(idx, pos)
    recall = {k: _recall(ranks, counted, k) for k in ks}
    return RecallResult(recall, counted, len(pos) - counted, threshold, ranks)


def recall_at_one_percent(query_desc, db_desc, query_xy, db_xy, threshold: float = 25.0,
                          backend: str = "auto") -> float:
    """R@1%: recall at K = max(1, round(1 % of the database size))."""
    k = _one_percent_k(len(db_desc))
    return recall_at_k(query_desc, db_desc, query_xy, db_xy, (k,), threshold, backend)[k]


def recall_table(query_desc, db_desc, query_xy, db_xy, ks=(1, 5, 10), thresholds=(25.0,),
                 backend: str = "auto", index: str = "flat") -> RecallTable:
    """Recall@K and R@1% at every threshold (metres) from one search to depth max(max(ks), K_1%).

    query_desc [Nq, C], db_desc [Nd, C], query_xy [Nq, 2], db_xy [Nd, 2], numpy or torch. With the exact
    index each threshold's result equals ``recall_result(..., threshold=t, extra_k=K_1%)``.
    """
    ks, thresholds = _check_ks(ks), _check_thresholds(thresholds)
    check_index(backend, index)
    _check_counts(query_desc, db_desc, query_xy, db_xy)
    q, d = as_float32(query_desc), as_float32(db_desc)
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ValueError(f"descriptors must be [Nq, C] and [Nd, C], got {q.shape} and {d.shape}")
    if len(d) == 0:
        q_xy, d_xy = as_xy(query_xy, "query_xy"), as_xy(db_xy, "db_xy")
        return recall_table_from_ranking(np.zeros((len(q), 0), np.int64), q_xy, d_xy, ks, thresholds, backend, index)
    return recall_table_from_index(q, DescriptorIndex(d, index, backend), query_xy, db_xy, ks, thresholds)


def recall_table_from_index(query_desc, db_index: DescriptorIndex, query_xy, db_xy, ks=(1, 5, 10),
                            thresholds=(25.0,)) -> RecallTable:
    """:func:`recall_table` on a :class:`DescriptorIndex` already built over the database descriptors, so
    one database is indexed once for several query sets (eval.py's sensor drops).

    query_desc [Nq, C]; db_xy [Nd, 2] are the positions of the index's Nd entries. The table records the
    index's backend (as requested) and requested kind. Missing results of an approximate index (-1) count as
    misses, never as a database entry.
    """
    ks, thresholds = _check_ks(ks), _check_thresholds(thresholds)
    _check_counts(query_desc, range(len(db_index)), query_xy, db_xy)
    q_xy, d_xy = as_xy(query_xy, "query_xy"), as_xy(db_xy, "db_xy")
    _, idx = db_index.search(query_desc, max(max(ks), _one_percent_k(len(d_xy))))
    return recall_table_from_ranking(idx, q_xy, d_xy, ks, thresholds, db_index.backend, db_index.requested)


def recall_table_from_scores(scores, query_xy, db_xy, ks=(1, 5, 10), thresholds=(25.0,)) -> RecallTable:
    """The :func:`recall_table` of a precomputed similarity matrix ``scores`` [Nq, Nd] (higher = better),
    for matchers that score pairs instead of embedding them (e.g. ``agplace.baselines.geometric``).

    Each query's database entries are ranked by descending score, ties by the lower database index (as the
    exact descriptor search breaks them); NaN scores rank last. The table records backend ``"scores"``,
    index ``"precomputed"``. Scores of -(squared) L2 descriptor distances give recall_table's table.
    """
    ks, thresholds = _check_ks(ks), _check_thresholds(thresholds)
    q_xy, d_xy = as_xy(query_xy, "query_xy"), as_xy(db_xy, "db_xy")
    s = np.asarray(as_numpy(scores), dtype=np.float64)
    if s.ndim != 2 or s.shape != (len(q_xy), len(d_xy)):
        raise ValueError(f"scores must be [Nq, Nd] = [{len(q_xy)}, {len(d_xy)}], got shape {s.shape}")
    depth = min(max(max(ks), _one_percent_k(len(d_xy))), len(d_xy))
    key = np.where(np.isnan(s), np.inf, -s)  # ascending key: best first, NaN last
    idx = np.argsort(key, axis=1, kind="stable")[:, :depth].astype(np.int64)
    return recall_table_from_ranking(idx, q_xy, d_xy, ks, thresholds, "scores", "precomputed")


def _check_thresholds(thresholds) -> tuple[float, ...]:
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or any(not t >= 0 for t in thresholds):
        raise ValueError(f"thresholds must be non-negative metres, got {thresholds}")
    return thresholds


def recall_table_from_ranking(idx: np.ndarray, q_xy: np.ndarray, d_xy: np.ndarray, ks: tuple[int, ...],
                        thresholds: tuple[float, ...], backend: str, index: str) -> RecallTable:
    """The :class:`RecallTable` of a ranking: idx [Nq, depth] database indices, best first (-1 = missing)."""
    n_q, n_db = len(q_xy), len(d_xy)
    k1 = _one_percent_k(n_db)
    top1 = idx[:, 0].copy() if idx.shape[1] else np.full(n_q, -1, np.int64)
    top1_dist = np.full(n_q, np.nan)
    ok = top1 >= 0
    top1_dist[ok] = np.linalg.norm(q_xy[ok] - d_xy[top1[ok]], axis=1)
    tree = cKDTree(d_xy) if n_db else None
    nearest = tree.query(q_xy, k=1)[0].astype(np.float64) if n_db and n_q else np.full(n_q, np.nan)
    results = {}
    for t in thresholds:
        pos = positives(q_xy, d_xy, t, tree=tree)
        counted = sum(len(p) > 0 for p in pos)
        ranks = _first_match_ranks(idx, pos)
        results[t] = ThresholdRecall({k: _recall(ranks, counted, k) for k in ks}, counted, n_q - counted, t,
                                     ranks, _recall(ranks, counted, k1))
    return RecallTable(ks, k1, idx.shape[1], n_db, results, backend, index, idx, top1, top1_dist, nearest)


def _as_labels(seq, n: int, name: str) -> np.ndarray:
    a = as_numpy(seq)
    if a.dtype == object:
        a = a.astype(str) if all(isinstance(v, str) for v in a.ravel()) else a
    if a.ndim != 1 or len(a) != n:
        raise ValueError(f"{name} must be one sequence label per row ({n}), got shape {a.shape}")
    return a


def _plain(v):
    return v.item() if isinstance(v, np.generic) else v


def average_recall_over_pairs(query_desc, db_desc, query_xy, db_xy, query_seq, db_seq,
                              threshold: float = 25.0, backend: str = "auto") -> dict:
    """Oxford-style AR@1 and AR@1% (PointNetVLAD / MinkLoc protocol) over sequence pairs.

    For every query sequence a and database sequence b != a, a's queries are searched among b's database
    entries only; R@1 and R@1% (K = max(1, round(len(b) / 100))) leave out queries without a positive in b.
    AR is the mean over pairs with at least one counted query (NaN when none). query_seq [Nq], db_seq [Nd]:
    string or integer labels (lists, numpy, torch). Returns {"AR@1", "AR@1%", "pairs_counted", "threshold",
    "pairs": [{"query_seq", "db_seq", "queries", "R@1", "R@1%"}, ...]}.
    """
    _check_counts(query_desc, db_desc, query_xy, db_xy)
    q, d = as_float32(query_desc), as_float32(db_desc)
    q_xy, d_xy = as_xy(query_xy, "query_xy"), as_xy(db_xy, "db_xy")
    qs, ds = _as_labels(query_seq, len(q_xy), "query_seq"), _as_labels(db_seq, len(d_xy), "db_seq")
    if len(qs) and len(ds) and (qs.dtype.kind in "US") != (ds.dtype.kind in "US"):
        raise ValueError(f"query_seq and db_seq must both be strings or both numbers, "
                         f"got {qs.dtype} and {ds.dtype}")
    check_index(backend, "flat")
    pairs = []
    for a in np.unique(qs):
        qi = np.flatnonzero(qs == a)
        for b in np.unique(ds):
            if a == b:
                continue
            di = np.flatnonzero(ds == b)
            k = _one_percent_k(len(di))
            r = recall_result(q[qi], d[di], q_xy[qi], d_xy[di], ks=(1, k), threshold=threshold, backend=backend)
            pairs.append({"query_seq": _plain(a), "db_seq": _plain(b), "queries": int(r.queries),
                          "R@1": r.recall[1], "R@1%": r.recall[k]})
    counted = [p for p in pairs if p["queries"] > 0]
    mean = (lambda key: float(np.mean([p[key] for p in counted]))) if counted else (lambda key: float("nan"))
    return {"AR@1": mean("R@1"), "AR@1%": mean("R@1%"), "pairs": pairs, "pairs_counted": len(counted),
            "threshold": float(threshold)}


def chance_recall(query_xy, db_xy, ks=(1, 5, 10), threshold: float = 25.0) -> dict[int, float]:
    """{k: expected recall@k in percent of a uniformly random ranking} over the counted queries.

    A query with P positives among N database entries is missed at k with probability
    C(N - P, k) / C(N, k) (hypergeometric). On a database of consecutive frames P is large, so chance is
    far from zero: the baseline a trained model must beat. Queries without positives are left out.
    """
    ks = _check_ks(ks)
    q_xy, d_xy = as_xy(query_xy, "query_xy"), as_xy(db_xy, "db_xy")
    n = len(d_xy)
    p = np.array([len(x) for x in positives(q_xy, d_xy, threshold)], dtype=np.int64)
    p = p[p > 0]
    if len(p) == 0 or n == 0:
        return {k: float("nan") for k in ks}
    lg = np.vectorize(math.lgamma)
    out = {}
    for k in ks:
        kk = min(k, n)
        ok = (n - p) >= kk
        miss = np.zeros(len(p))
        if ok.any():
            m = n - p[ok]
            miss[ok] = np.exp(lg(m + 1) - lg(m - kk + 1) - lg(n + 1) + lg(n - kk + 1))
        out[k] = float(100.0 * np.mean(1.0 - miss))
    return out
