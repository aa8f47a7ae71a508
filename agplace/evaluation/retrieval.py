"""Nearest-neighbour search of query descriptors in a database: faiss (exact IndexFlatL2 by default,
HNSW or IVF-PQ for large databases), with an exact torch fallback when faiss is not installed.
Ground-truth neighbours come from a KD-tree on metric coordinates."""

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

INDEXES = ("flat", "hnsw", "ivfpq")
BACKENDS = ("auto", "faiss", "torch")
PQ_BITS = 8
IVFPQ_MIN_TRAIN = 2 ** PQ_BITS  # k-means needs at least one training vector per PQ centroid
HNSW_M = 32


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _as_float32(x) -> np.ndarray:
    return np.ascontiguousarray(_as_numpy(x), dtype=np.float32)


def as_xy(xy, name: str = "xy") -> np.ndarray:
    """Metric coordinates as float64 [N, 2]; a flat sequence is read as (x, y) pairs."""
    a = np.asarray(_as_numpy(xy), dtype=np.float64)
    if a.ndim == 1 and a.size % 2 == 0:
        a = a.reshape(-1, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be metric coordinates [N, 2], got shape {a.shape}")
    return a


def check_index(backend: str, index: str) -> None:
    """Raise ValueError for an unknown backend or index, or an approximate index without faiss."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}: one of {', '.join(map(repr, BACKENDS))}")
    if index not in INDEXES:
        raise ValueError(f"unknown index {index!r}: one of {', '.join(map(repr, INDEXES))}")
    torch_backend = backend == "torch" or (backend == "auto" and faiss is None)
    if torch_backend and index != "flat":
        why = "backend='torch'" if backend == "torch" else "faiss is not installed, so backend='auto' is torch"
        raise ValueError(f"index={index!r} needs faiss: {why}, which is exact only (use index='flat')")


def ivfpq_params(n: int, dim: int) -> tuple[int, int]:
    """(nlist, m) for an IVF-PQ index on n training vectors of width dim: nlist ~ 4 sqrt(n), capped so
    every list has >= 39 training points; m = the largest of 32, 16, ..., 1 that divides dim."""
    nlist = max(1, min(round(4 * math.sqrt(n)), n // 39))
    m = next(m for m in (32, 16, 8, 4, 2, 1) if dim % m == 0)
    return nlist, m


def _faiss_index(d: np.ndarray, index: str, k: int, nprobe: int):
    dim = d.shape[1]
    if index == "ivfpq" and len(d) < IVFPQ_MIN_TRAIN:
        warnings.warn(f"IVF-PQ needs >= {IVFPQ_MIN_TRAIN} database vectors to train {PQ_BITS}-bit codes, "
                      f"got {len(d)}: using the exact flat index instead", UserWarning, stacklevel=3)
        index = "flat"
    if index == "flat":
        ix = faiss.IndexFlatL2(dim)
    elif index == "hnsw":
        ix = faiss.IndexHNSWFlat(dim, HNSW_M)
        ix.hnsw.efSearch = max(64, k)
    else:
        nlist, m = ivfpq_params(len(d), dim)
        quantizer = faiss.IndexFlatL2(dim)
        ix = faiss.IndexIVFPQ(quantizer, dim, nlist, m, PQ_BITS)
        ix.train(d)
        ix.nprobe = min(nprobe, nlist)
    ix.add(d)
    return ix


def search(query_desc, db_desc, k: int, backend: str = "auto", index: str = "flat",
           nprobe: int = 16) -> np.ndarray:
    """Indices [Nq, min(k, Nd)] of the nearest database descriptors (squared L2), best first.

    query_desc [Nq, C], db_desc [Nd, C] (numpy or torch). backend: "faiss", "torch" or "auto" (faiss when
    importable). index: "flat" (exact), "hnsw" or "ivfpq" (approximate, faiss only; IVF-PQ trains on the
    database and falls back to flat with a warning below 256 vectors); nprobe: IVF lists visited (ivfpq only).
    Ties are broken by the lower database index with the torch backend and with faiss' flat index.
    Approximate indices may return fewer than k results for a query; missing entries are -1.
    """
    check_index(backend, index)
    if nprobe < 1:
        raise ValueError(f"nprobe must be >= 1, got {nprobe}")
    q, d = _as_float32(query_desc), _as_float32(db_desc)
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ValueError(f"descriptors must be [Nq, C] and [Nd, C], got {q.shape} and {d.shape}")
    if int(k) < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    k = min(int(k), len(d))
    if k == 0 or len(q) == 0:
        return np.zeros((len(q), k), dtype=np.int64)
    if backend == "faiss" or (backend == "auto" and faiss is not None):
        if faiss is None:
            raise RuntimeError("backend='faiss' but faiss is not installed (pip install faiss-cpu)")
        _, idx = _faiss_index(d, index, k, nprobe).search(q, k)
        return idx.astype(np.int64)
    qt, dt = torch.from_numpy(q).double(), torch.from_numpy(d).double()
    dist = torch.cdist(qt, dt) ** 2
    # stable sort keeps the lower index first among equal distances
    return torch.sort(dist, dim=1, stable=True).indices[:, :k].numpy().astype(np.int64)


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
