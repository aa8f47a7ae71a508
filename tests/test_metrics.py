"""Retrieval metrics on hand-made cases: ties, queries without positives, k beyond the database."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from agplace.retrieval import (
    average_recall_over_pairs,
    recall_at_k,
    recall_at_one_percent,
    recall_result,
    recall_table,
    search,
)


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


# ---------------------------------------------------------------- search options, tables, pairs


def _line_db():
    """4 tiles at x = 0, 30, 60, 90 m with one-hot descriptors, and 3 queries (dyadic values: exact ties).

    q0 at (8, 0), desc e0: ranking db0, then db1 < db2 < db3 (tied at distance^2 2, lower index first).
    q1 at (36, 0), desc (0, .5, 1, 0): db2 (0.25), db1 (1.25), then db0 / db3 tied at 2.25 -> [2, 1, 0, 3].
    q2 at (93, 4), desc e3: [3, 0, 1, 2]; it lies exactly 5 m (3-4-5) from db3.
    """
    db_xy = np.array([[0, 0], [30, 0], [60, 0], [90, 0]], float)
    db = np.eye(4, dtype=np.float32)
    q = np.array([[1, 0, 0, 0], [0, 0.5, 1, 0], [0, 0, 0, 1]], np.float32)
    q_xy = np.array([[8, 0], [36, 0], [93, 4]], float)
    return q, db, q_xy, db_xy


def test_ties_decide_recall_deterministically():
    # db0 and db1 share a descriptor; the query's place is db1's (db0 is 100 m away)
    db = np.array([[1, 0], [1, 0], [0, 1]], np.float32)
    db_xy = np.array([[100, 0], [0, 0], [50, 0]], float)
    q, q_xy = np.array([[1, 0]], np.float32), np.array([[0, 0]], float)
    for backend in ("torch", "faiss"):  # faiss last: a skip there leaves the torch half checked
        if backend == "faiss":
            pytest.importorskip("faiss")
        res = recall_result(q, db, q_xy, db_xy, ks=(1, 2), threshold=25.0, backend=backend)
        assert res.recall == {1: 0.0, 2: 100.0} and list(res.first_match_rank) == [2]  # db0 wins the tie
        swapped = recall_result(q, db, q_xy, db_xy[[1, 0, 2]], ks=(1,), backend=backend)
        assert swapped.recall == {1: 100.0}


def test_k_beyond_database_and_queries_without_positive():
    q, db, q_xy, db_xy = _line_db()
    q_xy = q_xy.copy()
    q_xy[2] = [500, 0]  # no tile within 25 m: left out of the denominator, counted in without_positive
    assert search(q, db, 10).shape == (3, 4)
    t = recall_table(q, db, q_xy, db_xy, ks=(1, 3, 50), thresholds=(25,))
    assert t.depth == 4 and t.topk.shape == (3, 4) and t.k_one_percent == 1
    r = t.results[25.0]
    assert r.queries == 2 and r.without_positive == 1
    assert r.recall == {1: 100.0, 3: 100.0, 50: 100.0} and list(r.first_match_rank) == [1, 1, 0]
    assert r.recall_at_1_percent == 100.0
    empty = recall_table(q, db, q_xy + 1e4, db_xy, thresholds=(25,)).results[25.0]
    assert empty.queries == 0 and math.isnan(empty.recall[1]) and math.isnan(empty.recall_at_1_percent)


def test_r_at_1_percent_on_200_entries():
    # db i: descriptor (i, 0) at x = 100 i m, so each place has one positive within 25 m; K_1% = round(2) = 2
    n = 200
    db = np.stack([np.arange(n), np.zeros(n)], 1).astype(np.float32)
    db_xy = np.stack([np.arange(n) * 100.0, np.zeros(n)], 1)
    # qA desc 10.25 -> ranking 10, 11, 9; placed at db11 -> rank 2 (found at K=2, not at 1)
    # qB desc 20.25 -> ranking 20, 21, 19; placed at db19 -> rank 3 (not found at K=2)
    # qC desc 30 at db30 -> rank 1;  qD far away -> no positive
    q = np.array([[10.25, 0], [20.25, 0], [30, 0], [5, 0]], np.float32)
    q_xy = np.array([db_xy[11], db_xy[19], db_xy[30], [1e6, 0]])
    t = recall_table(q, db, q_xy, db_xy, ks=(1, 5))
    r = t.results[25.0]
    assert t.k_one_percent == 2 and r.queries == 3 and r.without_positive == 1
    assert list(r.first_match_rank) == [2, 3, 1, 0]
    assert r.recall[1] == pytest.approx(100 / 3) and r.recall[5] == 100.0
    assert r.recall_at_1_percent == pytest.approx(200 / 3)
    assert recall_at_one_percent(q, db, q_xy, db_xy) == pytest.approx(200 / 3)


def test_recall_table_matches_separate_calls_and_distances():
    q, db, q_xy, db_xy = _line_db()
    t = recall_table(q, db, q_xy, db_xy, ks=(1, 5), thresholds=(5, 10, 25))
    np.testing.assert_array_equal(t.topk, [[0, 1, 2, 3], [2, 1, 0, 3], [3, 0, 1, 2]])
    np.testing.assert_array_equal(t.top1, [0, 2, 3])
    # top-1: q0 -> db0 is 8 m away; q1 -> db2 is 24 m; q2 -> db3 is 5 m. Nearest tiles: 8, 6 (db1), 5 m
    np.testing.assert_allclose(t.top1_distance, [8, 24, 5])
    np.testing.assert_allclose(t.nearest_distance, [8, 6, 5])
    # 5 m: only q2 has a positive (exactly 5 m, inclusive) -> 1 counted, R@1 100
    # 10 m: q0 rank 1, q1 (db1 at 6 m) rank 2, q2 rank 1 -> R@1 = 2/3, R@5 = 100
    # 25 m: q0 {db0, db1} rank 1, q1 {db1, db2} rank 1, q2 {db3} rank 1 -> R@1 100
    expected = {5.0: (1, [0, 0, 1], 100.0), 10.0: (3, [1, 2, 1], 200 / 3), 25.0: (3, [1, 1, 1], 100.0)}
    for thr, (counted, ranks, r1) in expected.items():
        r = t.results[thr]
        assert r.queries == counted and list(r.first_match_rank) == ranks and r.recall[1] == pytest.approx(r1)
        sep = recall_result(q, db, q_xy, db_xy, ks=(1, 5), threshold=thr, extra_k=t.k_one_percent)
        assert (r.recall, r.queries, r.without_positive, r.threshold) == (
            sep.recall, sep.queries, sep.without_positive, sep.threshold)
        np.testing.assert_array_equal(r.first_match_rank, sep.first_match_rank)
        assert r.recall_at_1_percent == recall_at_one_percent(q, db, q_xy, db_xy, threshold=thr)
    d = json.loads(json.dumps(t.to_dict()))
    assert [row["threshold"] for row in d["thresholds"]] == [5.0, 10.0, 25.0]
    assert d["thresholds"][1]["R@1"] == pytest.approx(200 / 3) and d["thresholds"][1]["R@1%"] == pytest.approx(200 / 3)
    assert d["thresholds"][0]["without_positive"] == 2 and d["database"] == 4 and "topk" not in d
    # torch tensors in, same table out
    tt = recall_table(*(torch.as_tensor(a) for a in (q, db, q_xy, db_xy)), ks=(1, 5), thresholds=(5, 10, 25))
    np.testing.assert_array_equal(tt.topk, t.topk)
    assert tt.to_dict() == t.to_dict()


def test_faiss_and_torch_rank_alike_on_random_data():
    pytest.importorskip("faiss")
    rng = np.random.default_rng(3)
    qd, dd = rng.normal(size=(40, 32)).astype(np.float32), rng.normal(size=(300, 32)).astype(np.float32)
    q_xy, d_xy = rng.uniform(0, 500, (40, 2)), rng.uniform(0, 500, (300, 2))
    a = recall_table(qd, dd, q_xy, d_xy, ks=(1, 5, 10), thresholds=(25, 50), backend="faiss")
    b = recall_table(qd, dd, q_xy, d_xy, ks=(1, 5, 10), thresholds=(25, 50), backend="torch")
    np.testing.assert_array_equal(a.topk, b.topk)
    assert {k: v for k, v in a.to_dict().items() if k != "backend"} == \
        {k: v for k, v in b.to_dict().items() if k != "backend"}


@pytest.mark.parametrize("index", ["hnsw", "ivf", "ivfpq"])
def test_approximate_indices_find_the_exact_top1(index):
    pytest.importorskip("faiss")
    rng = np.random.default_rng(0)
    centres = 3 * rng.normal(size=(20, 32))
    db = (centres[rng.integers(0, 20, 2000)] + rng.normal(size=(2000, 32))).astype(np.float32)
    q = (db[rng.choice(2000, 200, replace=False)] + 0.3 * rng.normal(size=(200, 32))).astype(np.float32)
    exact = search(q, db, 1, backend="torch")[:, 0]
    approx = search(q, db, 5, backend="faiss", index=index)
    assert approx.shape == (200, 5)
    assert (approx[:, 0] == exact).mean() >= 0.9


def test_ivfpq_on_tiny_database_warns_and_is_exact():
    pytest.importorskip("faiss")
    rng = np.random.default_rng(4)
    qd, dd = rng.normal(size=(10, 8)).astype(np.float32), rng.normal(size=(100, 8)).astype(np.float32)
    with pytest.warns(UserWarning, match="flat index"):
        approx = search(qd, dd, 7, backend="faiss", index="ivfpq")
    np.testing.assert_array_equal(approx, search(qd, dd, 7, backend="faiss"))


def test_bad_inputs_raise():
    q, db, q_xy, db_xy = _line_db()
    with pytest.raises(ValueError, match="'flat', 'hnsw', 'ivf', 'ivfpq'"):
        search(q, db, 1, index="lsh")
    with pytest.raises(ValueError, match="exact only"):
        search(q, db, 1, backend="torch", index="hnsw")
    with pytest.raises(ValueError, match="unknown backend"):
        recall_table(q, db, q_xy, db_xy, backend="gpu")
    with pytest.raises(ValueError, match=r"\[Nq, C\]"):
        recall_table(q, db[:, :3], q_xy, db_xy)
    with pytest.raises(ValueError, match="counts differ"):
        recall_table(q, db, q_xy[:2], db_xy)
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        recall_table(q, db, np.zeros((3, 3)), db_xy)
    with pytest.raises(ValueError, match="query_seq"):
        average_recall_over_pairs(q, db, q_xy, db_xy, ["a", "b"], ["a"] * 4)
    with pytest.raises(ValueError, match="both be strings or both numbers"):
        average_recall_over_pairs(q, db, q_xy, db_xy, ["a", "b", "c"], [0, 1, 2, 3])


def _pairs_case():
    """Places P0..P3 at x = 0, 100, 200, 300 m; descriptor of place i = e_i (8-d), fillers 5 e_6.

    Database (order mixed): A = {P0, P1}; B = {P0, P1, P2}; C = {P0, P1} + 148 fillers far away (150
    entries, so K_1% = round(1.5) = 2 for C, 1 for A and B). C's P0 comes before C's P1.
    Queries: A: qA0 at P0 (desc e0), qA1 at P1 (desc e2, a wrong look), qA2 at P3 (no positive anywhere);
    B: qB0 at P2 (A and C have no P2); C: qC0 at P1 (desc e1), qC1 at P2 (desc e0, wrong).
    """
    e = np.eye(8, dtype=np.float32)

    def x(place: int) -> list[float]:
        return [100.0 * place, 0.0]

    db = [("C", 0, e[0]), ("B", 0, e[0]), ("A", 0, e[0])]
    db += [("C", None, 5 * e[6])] * 74 + [("A", 1, e[1]), ("B", 1, e[1]), ("C", 1, e[1]), ("B", 2, e[2])]
    db += [("C", None, 5 * e[6])] * 74
    db_xy = [x(p) if p is not None else [1e4 + 100.0 * i, 0.0] for i, (_, p, _) in enumerate(db)]
    queries = [("A", 0, e[0]), ("A", 1, e[2]), ("A", 3, e[3]), ("B", 2, e[2]), ("C", 1, e[1]), ("C", 2, e[0])]
    return (np.stack([v for *_, v in queries]), np.stack([v for *_, v in db]),
            np.array([x(p) for _, p, _ in queries]), np.array(db_xy),
            [s for s, *_ in queries], [s for s, *_ in db])


def test_average_recall_over_pairs_hand_case():
    q, db, q_xy, db_xy, q_seq, db_seq = _pairs_case()
    assert db_seq.count("C") == 150
    out = average_recall_over_pairs(q, db, q_xy, db_xy, q_seq, db_seq, threshold=25.0)
    # (A,B): qA0 -> B.P0 right; qA1 (e2) -> B.P2 wrong; qA2 no positive -> 1/2 -> R@1 50, R@1% (K=1) 50
    # (A,C): qA0 right; qA1 (e2) ties C.P0 / C.P1 at distance^2 2, lower index C.P0 first (wrong),
    #        C.P1 second -> R@1 50, R@1% (K=2) 100
    # (B,A), (B,C): qB0 at P2 has no positive in A or C -> 0 queries, not counted, NaN
    # (C,A): qC0 -> A.P1 right; qC1 no P2 in A -> 1/1 -> 100, 100
    # (C,B): qC0 -> B.P1 right; qC1 (e0) -> B.P0 wrong (B.P2 is the positive) -> 50, 50
    # AR@1 = (50 + 50 + 100 + 50) / 4 = 62.5;  AR@1% = (50 + 100 + 100 + 50) / 4 = 75
    assert out["AR@1"] == pytest.approx(62.5) and out["AR@1%"] == pytest.approx(75.0)
    assert out["pairs_counted"] == 4
    got = {(p["query_seq"], p["db_seq"]): (p["queries"], p["R@1"], p["R@1%"]) for p in out["pairs"]}
    assert set(got) == {("A", "B"), ("A", "C"), ("B", "A"), ("B", "C"), ("C", "A"), ("C", "B")}
    assert got[("A", "B")] == (2, 50.0, 50.0) and got[("A", "C")] == (2, 50.0, 100.0)
    assert got[("C", "A")] == (1, 100.0, 100.0) and got[("C", "B")] == (2, 50.0, 50.0)
    assert got[("B", "A")][0] == 0 and math.isnan(got[("B", "A")][1]) and math.isnan(got[("B", "C")][2])
    json.dumps(out)
    # integer labels as numpy / torch, torch descriptors: same numbers, labels back as Python ints
    ids = {"A": 0, "B": 1, "C": 2}
    out_int = average_recall_over_pairs(torch.as_tensor(q), torch.as_tensor(db), q_xy, db_xy,
                                        np.array([ids[s] for s in q_seq]), torch.tensor([ids[s] for s in db_seq]),
                                        backend="torch")
    assert (out_int["AR@1"], out_int["AR@1%"], out_int["pairs_counted"]) == (62.5, 75.0, 4)
    assert {(p["query_seq"], p["db_seq"]) for p in out_int["pairs"]} == {(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)}
    assert all(type(p["query_seq"]) is int for p in out_int["pairs"])


def test_average_recall_nan_when_no_pair_counts():
    q, db, q_xy, db_xy, q_seq, db_seq = _pairs_case()
    out = average_recall_over_pairs(q, db, q_xy + 1e6, db_xy, q_seq, db_seq)
    assert out["pairs_counted"] == 0 and math.isnan(out["AR@1"]) and math.isnan(out["AR@1%"])
    same = average_recall_over_pairs(q, db, q_xy, db_xy, ["A"] * 6, ["A"] * len(db_seq))  # only a == b pairs
    assert same["pairs"] == [] and math.isnan(same["AR@1"])


def test_chance_recall_hand_case_and_simulation():
    """Random-ranking recall: hand values (hypergeometric) and agreement with shuffled rankings."""
    from agplace.retrieval import chance_recall

    db = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])
    q = np.array([[1.0, 0.0], [50.0, 0.0], [1000.0, 0.0]])  # q0: 1 positive; q1: 0 (50 m); q2: none
    ch = chance_recall(q, db, ks=(1, 2, 4, 10), threshold=25.0)
    assert ch == pytest.approx({1: 25.0, 2: 50.0, 4: 100.0, 10: 100.0})
    # q at 50 m with a 60 m threshold has 2 positives (0 and 100): miss at k=1 is 2/4, at k=2 1/6
    ch = chance_recall(np.array([[50.0, 0.0]]), db, ks=(1, 2, 3), threshold=60.0)
    assert ch == pytest.approx({1: 50.0, 2: 100.0 * (1 - 1 / 6), 3: 100.0})
    assert np.isnan(chance_recall(np.array([[1e4, 0.0]]), db, ks=(1,))[1])
    # against random descriptors, the average over many draws approaches chance
    rng = np.random.default_rng(0)
    d_xy = np.stack([np.arange(60) * 4.0, np.zeros(60)], 1)
    q_xy = d_xy[::3] + 1.0
    sims = []
    for _ in range(300):
        sims.append(recall_result(rng.normal(size=(len(q_xy), 8)), rng.normal(size=(60, 8)), q_xy, d_xy,
                                  ks=(1, 5), threshold=10.0, backend="torch").recall)
    expect = chance_recall(q_xy, d_xy, ks=(1, 5), threshold=10.0)
    assert np.mean([s[1] for s in sims]) == pytest.approx(expect[1], abs=1.5)
    assert np.mean([s[5] for s in sims]) == pytest.approx(expect[5], abs=1.5)
