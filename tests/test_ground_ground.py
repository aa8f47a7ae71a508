"""The ground-ground protocol's metric (agplace.evaluation.ground_ground, the paper's Table 3): AR@1 and
AR@1% over (query drive, database drive) pairs, checked against a brute-force computation
(tests/helpers/ground_ground_reference.py), and the request's checks."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.ground_ground_reference import brute_force

from agplace.evaluation import EvalError, EvalRequest
from agplace.evaluation.ground_ground import chance_average, drive_pairs, ground_ground_recall


@pytest.fixture(scope="module")
def drives():
    """Three drives of 250 frames along the same 1 km road (two one way, one with a 300 m detour), unit
    descriptors that are a noisy function of the position: K of R@1% is 3 (not 1)."""
    rng = np.random.default_rng(0)
    xy, seq = [], []
    for name, offset in (("2019-01-10-11-46-21", 0.0), ("2019-01-10-12-32-52", 1.7), ("2019-01-11-13-24-51", 3.1)):
        s = np.sort(rng.uniform(0, 1000, 250))
        p = np.column_stack([s, np.full(250, offset)])
        if offset == 3.1:
            p[200:, 1] += 300.0  # a detour: no positive in the other drives
        xy.append(p)
        seq += [name] * 250
    xy = np.concatenate(xy)
    basis = rng.normal(size=(2, 64))
    desc = np.sin(xy[:, :1] / 40.0 * basis[:1] + xy[:, 1:] / 40.0 * basis[1:]) + rng.normal(0, 0.6, (len(xy), 64))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return desc.astype(np.float32), xy, np.array(seq)


@pytest.mark.parametrize("query, database", [(None, None), (["2019-01-10-11-46-21", "2019-01-11-13-24-51"],
                                                             ["2019-01-10-12-32-52"])])
def test_average_recall_matches_brute_force(drives, query, database):
    desc, xy, seq = drives
    pairs = drive_pairs(seq, query, database, "test")
    n_drives = len(set(seq))
    assert len(pairs) == (n_drives * (n_drives - 1) if query is None else 2) and all(a != b for a, b in pairs)
    res = ground_ground_recall(desc, desc, xy, xy, seq, seq, pairs, ks=(1, 5), thresholds=(10.0, 25.0),
                               backend="torch")
    for t in (10.0, 25.0):
        expect = brute_force(desc, desc, xy, xy, seq, seq, pairs, t)
        for p, (r1, r1p, n) in zip(res.pairs, expect):
            tab = p.table.results[t]
            assert p.table.k_one_percent == 3 and tab.queries == n
            assert tab.recall[1] == pytest.approx(r1) and tab.recall_at_1_percent == pytest.approx(r1p)
        avg = res.average(t)
        counted = [e for e in expect if e[2] > 0]
        assert avg["pairs_counted"] == len(counted)
        assert avg["AR@K"][1] == pytest.approx(np.mean([e[0] for e in counted]))
        assert avg["AR@1%"] == pytest.approx(np.mean([e[1] for e in counted]))
        assert 0 <= avg["AR@K"][1] <= avg["AR@1%"] <= 100 and avg["AR@K"][1] <= avg["AR@K"][5]
    assert res.average(25.0)["AR@K"][1] > 50  # the descriptors carry the place: far above chance
    chance = chance_average(xy, xy, seq, seq, pairs, (1,), (25.0,))["25"]
    assert chance["AR@K"][1] < 10 and chance["AR@1%"] < 20


def test_faiss_and_torch_agree(drives):
    desc, xy, seq = drives
    pairs = drive_pairs(seq, None, None)
    a = ground_ground_recall(desc, desc, xy, xy, seq, seq, pairs, thresholds=(25.0,), backend="torch")
    b = ground_ground_recall(desc, desc, xy, xy, seq, seq, pairs, thresholds=(25.0,), backend="auto")
    assert a.average(25.0) == b.average(25.0)


def test_drive_pairs_errors():
    with pytest.raises(ValueError, match=r"--db-drives X: not a drive of the test split \(drives: A, B\)"):
        drive_pairs(["A", "B"], None, ["X"], "test")
    with pytest.raises(ValueError, match="no \\(query drive, database drive\\) pair of different drives"):
        drive_pairs(["A", "B"], ["A"], ["A"])
    assert drive_pairs(["B", "A", "A"], ["B"], None) == [("B", "A")]


def test_request_checks():
    ok = EvalRequest(config=["c.yaml"], ckpt="x.ckpt", protocol="ground-ground", query_drives=["A,B", "C"],
                     db_drives="D")
    assert ok.query_drives == ["A", "B", "C"] and ok.db_drives == ["D"]
    for kwargs, says in (({"database": "grid"}, "--database grid"), ({"maptype": ["satellite"]}, "--maptype"),
                         ({"index": "hnsw"}, "--index hnsw"), ({"ckpt": None, "baseline": "geometric"}, "needs --ckpt"),
                         ({"query_drives": [","]}, "at least one drive")):
        with pytest.raises(EvalError, match=says):
            EvalRequest(**{"config": ["c.yaml"], "ckpt": "x.ckpt", "protocol": "ground-ground", **kwargs})
    with pytest.raises(EvalError, match="belong to --protocol ground-ground"):
        EvalRequest(config=["c.yaml"], ckpt="x.ckpt", query_drives=["A"])
    with pytest.raises(EvalError, match="--protocol 'ground'"):
        EvalRequest(config=["c.yaml"], ckpt="x.ckpt", protocol="ground")
