"""Retrieval metrics on hand-made cases: ties, queries without positives, k beyond the database."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agplace.evaluation import recall_at_k, recall_at_one_percent, recall_result, search


def test_hand_case():
    # database: 4 tiles on a line 0, 30, 60, 90 m; descriptors one-hot
    db_xy = np.array([[0, 0], [30, 0], [60, 0], [90, 0]], float)
    db = np.eye(4, dtype=np.float32)
    # q0 at 2 m, best match db2 (wrong), second db0 (right) -> found at 2
    # q1 at 61 m, best db2 (right) -> found at 1
    # q2 at 500 m: no tile within 25 m -> left out
    q = np.array([[0.5, 0, 0.9, 0], [0, 0, 1, 0], [1, 0, 0, 0]], np.float32)
    q_xy = np.array([[2, 0], [61, 0], [500, 0]], float)
    res = recall_result(q, db, q_xy, db_xy, ks=(1, 2, 10), threshold=25.0)
    assert res.queries == 2 and res.without_positive == 1
    assert res.recall == {1: 50.0, 2: 100.0, 10: 100.0}  # k=10 > database size is fine
    assert list(res.first_match_rank) == [2, 1, 0]
    tight = recall_result(q, db, q_xy, db_xy, ks=(1,), threshold=1.5)  # q0 is 2 m from db0: no positive now
    assert tight.queries == 1 and tight.recall == {1: 100.0}


def test_ties_break_to_lower_index_and_backends_agree():
    db = np.array([[1, 0], [1, 0], [0, 1]], np.float32)
    q = np.array([[1, 0], [0, 1]], np.float32)
    for backend in ("faiss", "torch"):
        idx = search(q, db, 3, backend=backend)
        assert list(idx[0][:2]) == [0, 1] and idx[1][0] == 2
    rng = np.random.default_rng(0)
    qd, dd = rng.normal(size=(50, 16)).astype(np.float32), rng.normal(size=(200, 16)).astype(np.float32)
    np.testing.assert_array_equal(search(qd, dd, 10, "faiss"), search(qd, dd, 10, "torch"))


def test_no_positive_at_all_and_r_at_1_percent():
    q = np.ones((2, 3), np.float32)
    res = recall_result(q, q, [[0, 0], [0, 0]], [[1000, 0], [2000, 0]])
    assert res.queries == 0 and res.without_positive == 2 and all(math.isnan(v) for v in res.recall.values())
    # 250-tile database: R@1% uses K = round(2.5) = 3 (half rounds up)
    rng = np.random.default_rng(1)
    db = rng.normal(size=(250, 8)).astype(np.float32)
    db_xy = np.stack([np.arange(250) * 100.0, np.zeros(250)], 1)
    qd = db[[10, 20]] + 0.0
    assert recall_at_one_percent(qd, db, db_xy[[10, 20]], db_xy) == 100.0
    with pytest.raises(ValueError, match="counts differ"):
        recall_at_k(qd, db, db_xy[:3], db_xy)
