"""The model's ranking and the geometric floor's, fused: each query's database scored by both at once.

The re-ranking (:mod:`agplace.evaluation.rerank`) looks only at the model's top K, so it cannot find a
place the model ranked lower. On a large database the floor finds places the model misses, and the model
finds some the floor misses (``docs/training.md``, "A database on the road network"). Here every entry
gets both scores. Per query, each score is standardised over the database (zero mean, unit deviation:
cosine similarity and NCC live on different scales), and the ranking is by ``z(floor) + weight z(model)``.
The floor needs the LiDAR scan and the heading, so a row with the LiDAR failing is not fused.
"""

from __future__ import annotations

import numpy as np

from agplace.common.conditions import FUSED, FUSED_SUFFIX
from agplace.retrieval.metrics import recall_table_from_scores

from .extract import fuse_aerial


def standardise(scores: np.ndarray) -> np.ndarray:
    """[Nq, Nd] scores, each row (a query) shifted to mean 0 and scaled to standard deviation 1 (a
    constant row becomes 0)."""
    s = np.asarray(scores, np.float64)
    sd = s.std(axis=1, keepdims=True)
    return ((s - s.mean(axis=1, keepdims=True)) / np.where(sd > 0, sd, 1.0)).astype(np.float32)


def fused_scores(model: np.ndarray, floor: np.ndarray, weight: float) -> np.ndarray:
    """[Nq, Nd] ``z(floor) + weight z(model)``, both [Nq, Nd] (higher = better)."""
    if model.shape != floor.shape:
        raise ValueError(f"model scores {model.shape} and floor scores {floor.shape} differ in shape")
    return standardise(floor) + float(weight) * standardise(model)


def fused_rows(proto, module, aerial: dict, ground: dict, sets: dict, floor_scores: dict, drops: list[str],
               weight: float) -> tuple[list[dict], list[list], dict]:
    """(metrics rows, per-query CSV rows, {(label, drop): RecallTable}) of every label the floor scored and
    every drop with the LiDAR: ``ground`` {drop: [Nq, D]}, ``aerial`` the database's per-type descriptors,
    ``floor_scores`` {label: [Nq, Nd]} (:class:`agplace.evaluation.baseline.BaselineResult` ``scores``)."""
    rows, csv_rows, tables = [], [], {}
    for label, types in sets.items():
        if label not in floor_scores:
            continue
        db = fuse_aerial(module, aerial, types)
        for drop in (d for d in drops if d != "lidar"):
            scores = fused_scores(ground[drop] @ db.T, floor_scores[label], weight)
            tab = recall_table_from_scores(scores, proto.q_xy, proto.d_xy, ks=proto.table_ks,
                                           thresholds=proto.thresholds)
            tables[(label, drop)] = tab
            rows.append({"maptype": label, "maptypes": list(types), "drop": drop, "method": FUSED,
                         "fusion": {"weight": float(weight), "score": "z(floor) + weight z(model), per query"},
                         "thresholds": proto.recall_fields(tab)})
            csv_rows += proto.csv_rows(tab, label, f"{drop}{FUSED_SUFFIX}")
    return rows, csv_rows, tables
