"""A brute-force reference of the ground-ground protocol's metric (AR@1 and AR@1% over (query drive,
database drive) pairs), shared by tests/test_ground_ground.py and tests/test_robotcar.py."""

from __future__ import annotations

import math

import numpy as np


def brute_force(qd, dd, q_xy, d_xy, q_seq, d_seq, pairs, threshold=25.0):
    """Per pair: (R@1, R@1%, counted queries) by hand: a query with no database frame of the pair's drive
    within the threshold is left out; K of R@1% = max(1, round(frames / 100)), halves up."""
    out = []
    for a, b in pairs:
        qi, di = np.flatnonzero(q_seq == a), np.flatnonzero(d_seq == b)
        k1 = max(1, math.floor(len(di) / 100 + 0.5))
        n = top1 = top_pct = 0
        for i in qi:
            dist = np.linalg.norm(d_xy[di] - q_xy[i], axis=1)
            if not (dist <= threshold).any():
                continue
            n += 1
            order = np.argsort(((dd[di] - qd[i]) ** 2).sum(axis=1), kind="stable")
            top1 += bool(dist[order[0]] <= threshold)
            top_pct += bool((dist[order[:k1]] <= threshold).any())
        out.append((100.0 * top1 / n if n else math.nan, 100.0 * top_pct / n if n else math.nan, n))
    return out
