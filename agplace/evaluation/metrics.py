"""Retrieval metrics: recall@K at a distance threshold (the paper's R@1/5/10 at 25 m) and R@1%.

A query counts as found at K when one of its top-K database entries lies within ``threshold`` metres.
Queries with no database entry within the threshold cannot be found and are left out of the denominator;
their number is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .retrieval import positives, search


@dataclass
class RecallResult:
    """recall[k] in percent; ``queries`` counted, ``without_positive`` left out; first_match_rank per
    query (1-based rank of the first true match within the searched depth, 0 = none / no positive)."""

    recall: dict[int, float]
    queries: int
    without_positive: int
    threshold: float
    first_match_rank: np.ndarray = field(repr=False)


def recall_at_k(query_desc, db_desc, query_xy, db_xy, ks=(1, 5, 10), threshold: float = 25.0,
                backend: str = "auto") -> dict[int, float]:
    """{k: recall in percent} (see :func:`recall_result` for counts and ranks)."""
    return recall_result(query_desc, db_desc, query_xy, db_xy, ks, threshold, backend).recall


def recall_result(query_desc, db_desc, query_xy, db_xy, ks=(1, 5, 10), threshold: float = 25.0,
                  backend: str = "auto", extra_k: int = 0) -> RecallResult:
    ks = tuple(int(k) for k in ks)
    if any(k < 1 for k in ks):
        raise ValueError(f"ks must be positive, got {ks}")
    n_q = len(query_xy)
    if len(query_desc) != n_q or len(db_desc) != len(db_xy):
        raise ValueError(f"descriptor/position counts differ: queries {len(query_desc)} vs {n_q}, "
                         f"database {len(db_desc)} vs {len(db_xy)}")
    pos = positives(query_xy, db_xy, threshold)
    has_pos = np.array([len(p) > 0 for p in pos], dtype=bool)
    depth = max(max(ks), extra_k)
    idx = search(query_desc, db_desc, depth, backend=backend)
    ranks = np.zeros(n_q, dtype=np.int64)
    for i in range(n_q):
        if has_pos[i]:
            hit = np.isin(idx[i], pos[i])
            ranks[i] = int(np.argmax(hit)) + 1 if hit.any() else 0
    counted = int(has_pos.sum())
    recall = {}
    for k in ks:
        found = ((ranks > 0) & (ranks <= k) & has_pos).sum()
        recall[k] = float(100.0 * found / counted) if counted else float("nan")
    return RecallResult(recall, counted, n_q - counted, threshold, ranks)


def recall_at_one_percent(query_desc, db_desc, query_xy, db_xy, threshold: float = 25.0,
                          backend: str = "auto") -> float:
    """R@1%: recall at K = max(1, round(1 % of the database size))."""
    k = max(1, int(math.floor(len(db_desc) / 100.0 + 0.5)))
    return recall_at_k(query_desc, db_desc, query_xy, db_xy, (k,), threshold, backend)[k]
