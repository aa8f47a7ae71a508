"""What kind of place a query is, relative to the training frames: seen from the same direction, seen only
from the other direction, or unseen.

A validation split predicts the test split only when it holds the same kinds of places. On a drive split by
frame order, the test split's places are partly streets no training frame drove, partly streets driven the
other way, while the validation split carved next to the training frames (the last stretch of each drive's
training part) may hold mostly places seen in training. :func:`place_kinds` labels each query so that the
split's make-up, and a model's recall per kind, can be compared (``benchmarks/split_places.py``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

SAME, OTHER, UNSEEN = "seen, same direction", "seen, other direction only", "unseen"
KINDS = (SAME, OTHER, UNSEEN)


def place_kinds(query_xy: np.ndarray, query_yaw: np.ndarray, train_xy: np.ndarray, train_yaw: np.ndarray,
                radius: float = 25.0, heading_tolerance_deg: float = 60.0) -> np.ndarray:
    """[Nq] labels of :data:`KINDS`: a query with no training frame within ``radius`` metres is unseen; else
    seen from the same direction when one of those frames' headings lies within ``heading_tolerance_deg``
    of the query's (an unknown heading counts as the same direction), else seen from the other direction only.

    query_xy [Nq, 2], train_xy [Nt, 2] metres; query_yaw [Nq], train_yaw [Nt] ENU radians."""
    q_xy = np.asarray(query_xy, np.float64).reshape(-1, 2)
    t_xy = np.asarray(train_xy, np.float64).reshape(-1, 2)
    q_yaw, t_yaw = np.asarray(query_yaw, np.float64), np.asarray(train_yaw, np.float64)
    out = np.full(len(q_xy), UNSEEN, dtype=object)
    if not len(t_xy) or not len(q_xy):
        return out
    tol = math.radians(heading_tolerance_deg)
    for i, near in enumerate(cKDTree(t_xy).query_ball_point(q_xy, radius)):
        if not near:
            continue
        diff = np.abs(np.angle(np.exp(1j * (t_yaw[near] - q_yaw[i]))))
        same = ~np.isfinite(diff) | (diff <= tol)
        out[i] = SAME if same.any() else OTHER
    return out


def kind_counts(kinds: np.ndarray) -> dict[str, int]:
    """{kind: count} over :data:`KINDS` (zeros included)."""
    return {k: int(np.sum(kinds == k)) for k in KINDS}
