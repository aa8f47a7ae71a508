"""Nearest-neighbour search of query descriptors in a database, and ground-truth neighbours from a KD-tree
on metric coordinates.

:class:`DescriptorIndex` is built once over a database and searched many times (eval.py searches one
database with several sensor conditions; a benchmark times thousands of queries), so nothing is rebuilt
per call. Its kinds: faiss ``IndexFlatL2`` ("flat", exact, the default), HNSW ("hnsw"), IVF with exact
vectors ("ivf") and IVF-PQ ("ivfpq"); without faiss an exact torch search stands in for "flat".
:func:`search` is the one-shot functional form on top of it. Distances are squared L2 everywhere; on
unit descriptors that ranks as the inner product does (|q - d|^2 = 2 - 2 q.d).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from scipy.spatial import cKDTree

try:  # faiss is a dependency, but the search must still work without it
    import faiss
except ImportError:  # pragma: no cover - exercised by forcing backend="torch"
    faiss = None

INDEXES = ("flat", "hnsw", "ivf", "ivfpq")
BACKENDS = ("auto", "faiss", "torch")
PQ_BITS = 8
IVFPQ_MIN_TRAIN = 2 ** PQ_BITS  # k-means needs at least one training vector per PQ centroid
IVFPQ_NPROBE = 16  # the IVF-PQ default since before issue 13
HNSW_M = 32  # neighbours per HNSW node (faiss' M)
HNSW_EF_CONSTRUCTION = 40  # faiss' own default, what every HNSW index here was built with before issue 13
HNSW_EF_SEARCH = 64  # at least k is used
IVF_POINTS_PER_LIST = 39  # faiss' k-means warns below 39 training points per centroid
IVF_TRAIN_PER_LIST = 64  # training subsample: this many database vectors per list (at most the database)
IVF_KMEANS_ITERS = 10
MISSING = -1  # the index of a missing result (approximate indices); its distance is +inf
_TORCH_CHUNK = 1 << 24  # torch backend: query rows per chunk x database rows held at once


def as_numpy(x) -> np.ndarray:
    """``x`` as a numpy array (a torch tensor detached and moved to the CPU)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def as_float32(x) -> np.ndarray:
    """``x`` (numpy or torch) as a C-contiguous float32 array."""
    return np.ascontiguousarray(as_numpy(x), dtype=np.float32)


def as_xy(xy, name: str = "xy") -> np.ndarray:
    """Metric coordinates as float64 [N, 2]; a flat sequence is read as (x, y) pairs."""
    a = np.asarray(as_numpy(xy), dtype=np.float64)
    if a.ndim == 1 and a.size % 2 == 0:
        a = a.reshape(-1, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be metric coordinates [N, 2], got shape {a.shape}")
    return a


def _torch_backend(backend: str) -> bool:
    return backend == "torch" or (backend == "auto" and faiss is None)


def check_index(backend: str, index: str) -> None:
    """Raise ValueError for an unknown backend or index, or an approximate index without faiss."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}: one of {', '.join(map(repr, BACKENDS))}")
    if index not in INDEXES:
        raise ValueError(f"unknown index {index!r}: one of {', '.join(map(repr, INDEXES))}")
    if _torch_backend(backend) and index != "flat":
        why = "backend='torch'" if backend == "torch" else "faiss is not installed, so backend='auto' is torch"
        raise ValueError(f"index={index!r} needs faiss: {why}, which is exact only (use index='flat')")


def ivfpq_params(n: int, dim: int) -> tuple[int, int]:
    """(nlist, m) for an IVF-PQ index on n training vectors of width dim: nlist ~ 4 sqrt(n), capped so
    every list has >= 39 training points; m = the largest of 32, 16, ..., 1 that divides dim."""
    nlist = max(1, min(round(4 * math.sqrt(n)), n // IVF_POINTS_PER_LIST))
    m = next(m for m in (32, 16, 8, 4, 2, 1) if dim % m == 0)
    return nlist, m


def ivf_nlist(n: int) -> int:
    """IVF lists for n database vectors: ~4 sqrt(n) (4000 at 1M), capped so that every list has at least
    39 training points (faiss' k-means minimum); 0 when n is too small for two such lists."""
    nlist = min(round(4 * math.sqrt(n)), n // IVF_POINTS_PER_LIST)
    return nlist if nlist >= 2 else 0


def ivf_nprobe(nlist: int) -> int:
    """Default lists visited per query: ~sqrt(nlist) (63 of 4000 at 1M). On 1M random 256-d unit vectors
    with noisy-copy queries this keeps the exact top-1 on >= 95 % of queries (benchmarks/search.py)."""
    return max(1, min(nlist, math.ceil(math.sqrt(nlist))))


class DescriptorIndex:
    """A nearest-neighbour index over a database of descriptors, built once and searched many times.

    database [N, D] (numpy or torch; copied as float32). kind: "flat" (exact), "hnsw", "ivf" or "ivfpq"
    (approximate, faiss only). backend: "faiss", "torch" (exact "flat" only) or "auto" (faiss when
    importable). Parameters of the approximate kinds (None = the default named):

    - hnsw: ``hnsw_m`` neighbours per node (32), ``ef_construction`` (40, faiss' default),
      ``ef_search`` (64; at least k is used);
    - ivf: ``nlist`` lists (:func:`ivf_nlist`, ~4 sqrt(N)), ``nprobe`` lists visited (:func:`ivf_nprobe`,
      ~sqrt(nlist)), k-means trained on ``train_size`` database vectors drawn with ``seed``
      (64 per list, at most N), ``kmeans_iters`` iterations (10). Below 78 vectors (two lists of 39) it
      falls back to the exact flat index with a warning; an explicit ``nlist`` larger than N is an error;
    - ivfpq: nlist and m from :func:`ivfpq_params`, ``nprobe`` (16); below 256 vectors flat with a warning.

    ``kind`` is the index actually built (after a fallback), ``requested`` the one asked for.
    """

    def __init__(self, database, kind: str = "flat", backend: str = "auto", *, nprobe: int | None = None,
                 nlist: int | None = None, train_size: int | None = None, kmeans_iters: int = IVF_KMEANS_ITERS,
                 hnsw_m: int = HNSW_M, ef_construction: int = HNSW_EF_CONSTRUCTION, ef_search: int = HNSW_EF_SEARCH,
                 seed: int = 0):
        check_index(backend, kind)
        for name, v in (("nprobe", nprobe), ("nlist", nlist), ("train_size", train_size)):
            if v is not None and v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        for name, v in (("kmeans_iters", kmeans_iters), ("hnsw_m", hnsw_m), ("ef_construction", ef_construction),
                        ("ef_search", ef_search)):
            if v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        d = as_float32(database)
        if d.ndim != 2:
            raise ValueError(f"database descriptors must be [Nd, C], got shape {d.shape}")
        self.requested, self.kind, self.backend = kind, kind, backend
        self.ntotal, self.dim = d.shape
        self.nprobe = self.nlist = None
        self.hnsw_m, self.ef_construction, self.ef_search = hnsw_m, ef_construction, ef_search
        self.train_size = None
        self._faiss = self._torch = None
        if _torch_backend(backend):
            self._torch = torch.from_numpy(d).double()
            return
        if faiss is None:
            raise RuntimeError("backend='faiss' but faiss is not installed (pip install faiss-cpu)")
        self.kind = self._fallback(kind, nlist)
        if self.kind == "flat":
            ix = faiss.IndexFlatL2(self.dim)
        elif self.kind == "hnsw":
            ix = faiss.IndexHNSWFlat(self.dim, hnsw_m)
            ix.hnsw.efConstruction = ef_construction
        elif self.kind == "ivf":
            ix = self._ivf(d, nlist, nprobe, train_size, kmeans_iters, seed)
        else:
            self.nlist, m = ivfpq_params(self.ntotal, self.dim)
            ix = faiss.IndexIVFPQ(faiss.IndexFlatL2(self.dim), self.dim, self.nlist, m, PQ_BITS)
            ix.train(d)
            self.nprobe = min(IVFPQ_NPROBE if nprobe is None else nprobe, self.nlist)
            ix.nprobe = self.nprobe
        ix.add(d)
        self._faiss = ix

    def _fallback(self, kind: str, nlist: int | None) -> str:
        """The kind to build: an IVF too small to partition is the exact flat index, with a warning."""
        n = self.ntotal
        if kind == "ivfpq" and n < IVFPQ_MIN_TRAIN:
            warnings.warn(f"IVF-PQ needs >= {IVFPQ_MIN_TRAIN} database vectors to train {PQ_BITS}-bit codes, "
                          f"got {n}: using the exact flat index instead", UserWarning, stacklevel=3)
            return "flat"
        if kind == "ivf" and nlist is None and ivf_nlist(n) == 0:
            warnings.warn(f"IVF needs >= {2 * IVF_POINTS_PER_LIST} database vectors for two lists of "
                          f"{IVF_POINTS_PER_LIST} training points, got {n}: using the exact flat index instead",
                          UserWarning, stacklevel=3)
            return "flat"
        return kind

    def _ivf(self, d: np.ndarray, nlist: int | None, nprobe: int | None, train_size: int | None,
             kmeans_iters: int, seed: int):
        n = self.ntotal
        if nlist is not None and nlist > n:
            raise ValueError(f"IVF with nlist={nlist} lists needs at least {nlist} database vectors, got {n}")
        self.nlist = ivf_nlist(n) if nlist is None else nlist
        self.nprobe = min(ivf_nprobe(self.nlist) if nprobe is None else nprobe, self.nlist)
        n_train = min(n, max(self.nlist, IVF_TRAIN_PER_LIST * self.nlist if train_size is None else train_size))
        train = d if n_train == n else d[np.sort(np.random.default_rng(seed).choice(n, n_train, replace=False))]
        self.train_size = n_train
        quantizer = faiss.IndexFlatL2(self.dim)
        ix = faiss.IndexIVFFlat(quantizer, self.dim, self.nlist, faiss.METRIC_L2)
        ix.cp.niter = kmeans_iters
        ix.cp.seed = seed
        ix.cp.max_points_per_centroid = max(256, math.ceil(n_train / self.nlist))  # we subsampled already
        ix.cp.min_points_per_centroid = 1  # an explicit small nlist / train_size is the caller's choice
        ix.train(train)
        ix.nprobe = self.nprobe
        self._quantizer = quantizer  # the IVF index points at it: keep it alive as long as the index
        return ix

    def __len__(self) -> int:
        return self.ntotal

    def params(self) -> dict:
        """What was built, for reports: kind, requested, backend, ntotal, dim and the kind's parameters."""
        out = {"kind": self.kind, "requested": self.requested, "backend": self.backend, "ntotal": self.ntotal,
               "dim": self.dim}
        if self.kind in ("ivf", "ivfpq"):
            out.update(nlist=self.nlist, nprobe=self.nprobe)
        if self.kind == "ivf":
            out.update(train_size=self.train_size, kmeans_iters=int(self._faiss.cp.niter))
        if self.kind == "hnsw":
            out.update(hnsw_m=self.hnsw_m, ef_construction=self.ef_construction, ef_search=self.ef_search)
        return out

    def set_nprobe(self, nprobe: int) -> None:
        """Lists visited per query from now on (ivf / ivfpq), capped at nlist; nprobe = nlist is exact."""
        if self.kind not in ("ivf", "ivfpq"):
            raise ValueError(f"nprobe is an IVF parameter; this index is {self.kind!r}")
        if nprobe < 1:
            raise ValueError(f"nprobe must be >= 1, got {nprobe}")
        self.nprobe = min(int(nprobe), self.nlist)
        self._faiss.nprobe = self.nprobe

    def search(self, queries, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances float32 [Nq, min(k, N)] squared L2, indices int64 [Nq, min(k, N)]), best first.

        queries [Nq, D]. Ties are broken by the lower database index with the torch backend and with faiss'
        flat index. An approximate index may find fewer than k results for a query (IVF: the visited lists
        hold fewer vectors); the missing entries are index -1 (:data:`MISSING`) with distance +inf, at the end
        of the row. Callers must not use -1 as a database index (numpy would read the last entry).
        """
        q = as_float32(queries)
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise ValueError(f"descriptors must be [Nq, C] and [Nd, C], got {q.shape} and ({self.ntotal}, {self.dim})")
        if int(k) < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        k = min(int(k), self.ntotal)
        if k == 0 or len(q) == 0:
            return np.zeros((len(q), k), dtype=np.float32), np.zeros((len(q), k), dtype=np.int64)
        if self._torch is not None:
            return self._torch_search(q, k)
        if self.kind == "hnsw":
            self._faiss.hnsw.efSearch = max(self.ef_search, k)
        dist, idx = self._faiss.search(q, k)
        idx = idx.astype(np.int64)
        missing = idx < 0
        if missing.any():
            dist = dist.copy()
            dist[missing] = np.inf
            idx[missing] = MISSING
        return dist, idx

    def _torch_search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact: float64 squared distances, a stable sort keeps the lower index first among equal ones."""
        dists, idxs = [], []
        step = max(1, _TORCH_CHUNK // max(1, self.ntotal))
        for s in range(0, len(q), step):
            dist = torch.cdist(torch.from_numpy(q[s:s + step]).double(), self._torch) ** 2
            srt = torch.sort(dist, dim=1, stable=True)
            dists.append(srt.values[:, :k].float().numpy())
            idxs.append(srt.indices[:, :k].numpy().astype(np.int64))
        return np.concatenate(dists), np.concatenate(idxs)


def search(query_desc, db_desc, k: int, backend: str = "auto", index: str = "flat",
           nprobe: int | None = None) -> np.ndarray:
    """Indices [Nq, min(k, Nd)] of the nearest database descriptors (squared L2), best first.

    query_desc [Nq, C], db_desc [Nd, C] (numpy or torch). backend: "faiss", "torch" or "auto" (faiss when
    importable). index: "flat" (exact), "hnsw", "ivf" or "ivfpq" (approximate, faiss only; see
    :class:`DescriptorIndex` for their parameters and small-database fallbacks); nprobe: IVF lists visited
    (ivf: ~sqrt(nlist), ivfpq: 16 by default). Builds the index for this one call: to search one database
    repeatedly build a :class:`DescriptorIndex` once. Ties are broken by the lower database index with the
    torch backend and with faiss' flat index. Approximate indices may return fewer than k results for a
    query; missing entries are -1.
    """
    check_index(backend, index)
    if nprobe is not None and nprobe < 1:
        raise ValueError(f"nprobe must be >= 1, got {nprobe}")
    q, d = as_float32(query_desc), as_float32(db_desc)
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ValueError(f"descriptors must be [Nq, C] and [Nd, C], got {q.shape} and {d.shape}")
    if int(k) < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if min(int(k), len(d)) == 0 or len(q) == 0:
        return np.zeros((len(q), min(int(k), len(d))), dtype=np.int64)
    return DescriptorIndex(d, index, backend, nprobe=nprobe).search(q, k)[1]


def positives(query_xy, db_xy, threshold: float, tree: cKDTree | None = None) -> list[np.ndarray]:
    """Database indices (sorted) within ``threshold`` metres of each query: query_xy [Nq, 2], db_xy [Nd, 2].

    ``tree``: a cKDTree already built on db_xy, to reuse across thresholds.
    """
    q = as_xy(query_xy, "query_xy")
    d = as_xy(db_xy, "db_xy")
    if len(d) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(q))]
    tree = cKDTree(d) if tree is None else tree
    return [np.asarray(sorted(p), dtype=np.int64) for p in tree.query_ball_point(q, r=threshold)]
