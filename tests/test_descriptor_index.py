"""DescriptorIndex: built once, searched many times; flat is brute force, IVF with every list probed is exact,
IVF and HNSW find the exact top-1 on clustered data, small databases fall back or fail clearly, and a
missing result (-1) is never read as a database entry."""

from __future__ import annotations

import numpy as np
import pytest

from agplace.retrieval import DescriptorIndex, recall_table, recall_table_from_index, search
from agplace.retrieval.index import MISSING, ivf_nlist, ivf_nprobe

faiss = pytest.importorskip("faiss")


def _random(nq: int, nd: int, dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(nq, dim)).astype(np.float32), rng.normal(size=(nd, dim)).astype(np.float32)


def _clustered(n: int = 2000, dim: int = 32, clusters: int = 20, nq: int = 200, seed: int = 0):
    """Database [n, dim] around `clusters` centres, queries [nq, dim] noisy copies of database rows."""
    rng = np.random.default_rng(seed)
    centres = 3 * rng.normal(size=(clusters, dim))
    db = (centres[rng.integers(0, clusters, n)] + rng.normal(size=(n, dim))).astype(np.float32)
    q = (db[rng.choice(n, nq, replace=False)] + 0.3 * rng.normal(size=(nq, dim))).astype(np.float32)
    return q, db


def _brute_force(q: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    d2 = ((q.astype(np.float64)[:, None, :] - db.astype(np.float64)[None]) ** 2).sum(-1)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d2, idx, 1), idx


@pytest.mark.parametrize("backend", ["faiss", "torch"])
def test_flat_equals_brute_force(backend):
    q, db = _random(30, 400, 16, seed=1)
    ix = DescriptorIndex(db, "flat", backend)
    dist, idx = ix.search(q, 7)
    ref_d, ref_i = _brute_force(q, db, 7)
    assert dist.dtype == np.float32 and idx.dtype == np.int64 and idx.shape == (30, 7)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-4, atol=1e-4)
    assert ix.params() == {"kind": "flat", "requested": "flat", "backend": backend, "ntotal": 400, "dim": 16}
    assert ix.search(q, 1000)[1].shape == (30, 400)  # k beyond the database: all of it
    assert ix.search(q[:0], 5)[1].shape == (0, 5) and ix.search(q, 0)[1].shape == (30, 0)


def test_ivf_with_every_list_probed_is_exact():
    q, db = _random(50, 3000, 24, seed=2)
    ix = DescriptorIndex(db, "ivf")
    assert ix.kind == "ivf" and ix.nlist == ivf_nlist(3000) == 76 and ix.nprobe == ivf_nprobe(76) == 9
    assert ix.train_size == 3000  # 64 per list would be 4864: the whole database
    ix.set_nprobe(10 ** 6)  # capped at nlist
    assert ix.nprobe == ix.nlist
    dist, idx = ix.search(q, 10)
    ref_d, ref_i = _brute_force(q, db, 10)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-4, atol=1e-4)


def test_ivf_trains_on_a_seeded_subsample():
    q, db = _random(20, 5000, 16, seed=3)
    a = DescriptorIndex(db, "ivf", nlist=20, train_size=800, seed=7)
    b = DescriptorIndex(db, "ivf", nlist=20, train_size=800, seed=7)
    assert a.train_size == 800 and a.params()["train_size"] == 800 and a.params()["kmeans_iters"] == 10
    np.testing.assert_array_equal(a.search(q, 5)[1], b.search(q, 5)[1])  # same subsample, same lists


@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_approximate_top1_on_clustered_data(kind):
    q, db = _clustered()
    exact = search(q, db, 1, backend="torch")[:, 0]
    _, idx = DescriptorIndex(db, kind).search(q, 5)
    assert idx.shape == (200, 5) and (idx >= 0).all()
    assert (idx[:, 0] == exact).mean() >= 0.95


def test_hnsw_parameters_reach_faiss():
    q, db = _clustered(n=1000)
    ix = DescriptorIndex(db, "hnsw", hnsw_m=8, ef_construction=20, ef_search=16)
    assert ix.params() == {"kind": "hnsw", "requested": "hnsw", "backend": "auto", "ntotal": 1000, "dim": 32,
                           "hnsw_m": 8, "ef_construction": 20, "ef_search": 16}
    assert ix._faiss.hnsw.efConstruction == 20
    ix.search(q, 5)
    assert ix._faiss.hnsw.efSearch == 16
    ix.search(q, 40)
    assert ix._faiss.hnsw.efSearch == 40  # never below k
    default = DescriptorIndex(db, "hnsw")  # the defaults every earlier HNSW search used
    assert (default.hnsw_m, default.ef_construction, default.ef_search) == (32, 40, 64)


def test_missing_results_are_marked_and_never_read_as_entries():
    """Two far-apart clusters in two IVF lists, one probed: k = 150 finds the query's own 100 vectors and
    marks 50 missing (-1, +inf) at the end of the row. The last database entry (index 199, which numpy
    would read for -1) lies in the other cluster but at the query's place: it must not count as found."""
    rng = np.random.default_rng(5)
    db = np.concatenate([rng.normal(size=(100, 8)), 100 + rng.normal(size=(100, 8))]).astype(np.float32)
    q = db[:1] + 0.01
    ix = DescriptorIndex(db, "ivf", nlist=2, nprobe=1)
    dist, idx = ix.search(q, 150)
    assert sorted(idx[0, :100]) == list(range(100))
    assert (idx[0, 100:] == MISSING).all() and np.isinf(dist[0, 100:]).all() and np.isfinite(dist[0, :100]).all()
    db_xy = np.stack([np.arange(200) * 100.0, np.zeros(200)], 1)
    q_xy = db_xy[[199]]  # the only positive within 25 m is entry 199
    t = recall_table_from_index(q, ix, q_xy, db_xy, ks=(1, 150), thresholds=(25,))
    r = t.results[25.0]
    assert r.queries == 1 and list(r.first_match_rank) == [0] and r.recall == {1: 0.0, 150: 0.0}
    assert t.topk.shape == (1, 150) and (t.topk[0, 100:] == -1).all()
    assert t.backend == "auto" and t.index == "ivf"


class _FindsNothing:
    """An index that finds nothing for any query (every probed list empty): all -1."""

    backend, requested = "faiss", "ivf"

    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def search(self, queries, k):
        return np.full((len(queries), k), np.inf, np.float32), np.full((len(queries), k), MISSING, np.int64)


def test_a_query_without_any_result_has_no_top1():
    db_xy = np.stack([np.arange(5) * 100.0, np.zeros(5)], 1)
    t = recall_table_from_index(np.zeros((2, 4), np.float32), _FindsNothing(5), db_xy[[4, 0]], db_xy, ks=(1, 5))
    assert list(t.top1) == [-1, -1] and np.isnan(t.top1_distance).all()
    assert list(t.results[25.0].first_match_rank) == [0, 0] and t.results[25.0].recall == {1: 0.0, 5: 0.0}


def test_small_database_falls_back_or_fails_clearly():
    q, db = _random(5, 60, 8, seed=6)
    assert ivf_nlist(60) == 0 and ivf_nlist(78) == 2
    with pytest.warns(UserWarning, match="IVF needs >= 78 database vectors.*flat index"):
        ix = DescriptorIndex(db, "ivf")
    assert ix.kind == "flat" and ix.requested == "ivf" and ix.params()["kind"] == "flat"
    np.testing.assert_array_equal(ix.search(q, 4)[1], _brute_force(q, db, 4)[1])
    with pytest.raises(ValueError, match="nlist=100 lists needs at least 100 database vectors, got 60"):
        DescriptorIndex(db, "ivf", nlist=100)
    with pytest.raises(ValueError, match="exact only"):
        DescriptorIndex(db, "ivf", backend="torch")
    with pytest.raises(ValueError, match="nprobe must be >= 1"):
        DescriptorIndex(db, "ivf", nprobe=0)
    with pytest.raises(ValueError, match="nprobe is an IVF parameter"):
        DescriptorIndex(db, "flat").set_nprobe(4)
    with pytest.raises(ValueError, match=r"\[Nq, C\]"):
        DescriptorIndex(db, "flat").search(q[:, :3], 1)
    with pytest.raises(ValueError, match=r"database descriptors must be \[Nd, C\]"):
        DescriptorIndex(db[0], "flat")


@pytest.mark.parametrize("kind", ["flat", "ivf", "ivfpq"])
def test_build_once_search_many_equals_the_functional_api(kind):
    q, db = _clustered(n=1500, nq=60, seed=8)
    ix = DescriptorIndex(db, kind)
    once = ix.search(q, 10)[1]
    np.testing.assert_array_equal(once, search(q, db, 10, index=kind))
    np.testing.assert_array_equal(np.concatenate([ix.search(q[:25], 10)[1], ix.search(q[25:], 10)[1]]), once)
    np.testing.assert_array_equal(np.concatenate([ix.search(q[i:i + 1], 10)[1] for i in range(5)]), once[:5])
    xy = np.random.default_rng(9).uniform(0, 300, (1560, 2))
    a = recall_table(q, db, xy[:60], xy[60:], ks=(1, 5), thresholds=(10, 25), index=kind)
    b = recall_table_from_index(q, ix, xy[:60], xy[60:], ks=(1, 5), thresholds=(10, 25))
    np.testing.assert_array_equal(a.topk, b.topk)
    assert a.to_dict() == b.to_dict()
