"""Nearest-neighbour search of query descriptors in a database: faiss (exact IndexFlatL2 by default,
HNSW for large databases), with a torch fallback when faiss is not installed. Ground-truth neighbours
come from a KD-tree on metric coordinates."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

try:  # faiss is a dependency, but the search must still work without it
    import faiss
except ImportError:  # pragma: no cover - exercised by forcing backend="torch"
    faiss = None


def _as_float32(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32))


def search(query_desc, db_desc, k: int, backend: str = "auto", index: str = "flat") -> np.ndarray:
    """Indices [Nq, min(k, Nd)] of the nearest database descriptors (squared L2), best first.

    backend: "faiss", "torch" or "auto" (faiss when importable); index: "flat" (exact) or "hnsw".
    Ties are broken by the lower database index with the torch backend and with faiss' flat index.
    """
    q, d = _as_float32(query_desc), _as_float32(db_desc)
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ValueError(f"descriptors must be [Nq, C] and [Nd, C], got {q.shape} and {d.shape}")
    k = min(k, len(d))
    if k == 0 or len(q) == 0:
        return np.zeros((len(q), k), dtype=np.int64)
    use_faiss = backend == "faiss" or (backend == "auto" and faiss is not None)
    if use_faiss:
        if faiss is None:
            raise RuntimeError("backend='faiss' but faiss is not installed (pip install faiss-cpu)")
        if index == "flat":
            ix = faiss.IndexFlatL2(d.shape[1])
        elif index == "hnsw":
            ix = faiss.IndexHNSWFlat(d.shape[1], 32)
        else:
            raise ValueError(f"unknown index {index!r}: 'flat' or 'hnsw'")
        ix.add(d)
        _, idx = ix.search(q, k)
        return idx.astype(np.int64)
    if backend not in ("torch", "auto"):
        raise ValueError(f"unknown backend {backend!r}: 'faiss', 'torch' or 'auto'")
    qt, dt = torch.from_numpy(q).double(), torch.from_numpy(d).double()
    dist = torch.cdist(qt, dt) ** 2
    # stable sort keeps the lower index first among equal distances
    return torch.sort(dist, dim=1, stable=True).indices[:, :k].numpy().astype(np.int64)


def positives(query_xy, db_xy, threshold: float) -> list[np.ndarray]:
    """Database indices within ``threshold`` metres of each query (KD-tree on metric coordinates)."""
    q = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    if len(d) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(q))]
    return [np.asarray(sorted(p), dtype=np.int64) for p in cKDTree(d).query_ball_point(q, r=threshold)]
