"""The requests of many crops at once, deduplicated: what :meth:`TileSource.plan` returns.

Crop ``i`` is the ``size`` px north-up tile centred on ``(lat[i], lon[i])``. A source whose crops are
mosaicked from XYZ tiles (xyz, local) plans on arrays (:class:`TileGridRequests`: each crop's tiles are an
index rectangle, the distinct tiles a sorted array of packed indices); a source with one request per crop
(google, wms) asks :meth:`TileSource.requests_for` crop by crop (:class:`PerCropRequests`). Either way the
keys are exactly those ``requests_for`` gives, crop by crop, in its order.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass

import mercantile
import numpy as np


@dataclass(frozen=True)
class TileRequest:
    """One request. ``key`` is its identity for the cache: stable and free of secrets (no API key);
    ``label`` is what logs, failures.csv and errors may show."""

    key: str
    label: str
    url: str = ""
    params: tuple[tuple[str, str], ...] = ()


# tile indices (tx, ty) packed into one int64, ty major: sorted ids are row-major (north to south, west to
# east); tx is offset so that a crop hanging over the antimeridian (tx = -1 or 2**zoom) still packs
_TX_OFFSET = 2**31
_TY_FACTOR = 2**32


def pack_tiles(tx: np.ndarray, ty: np.ndarray) -> np.ndarray:
    """(tx, ty) int arrays -> int64 tile ids, ordered by (ty, tx)."""
    return np.asarray(ty, dtype=np.int64) * _TY_FACTOR + (np.asarray(tx, dtype=np.int64) + _TX_OFFSET)


def unpack_tiles(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack_tiles`: (tx, ty)."""
    ids = np.asarray(ids, dtype=np.int64)
    return ids % _TY_FACTOR - _TX_OFFSET, ids // _TY_FACTOR


class CropRequests(ABC):
    """The distinct requests of ``n_crops`` crops, and which of them each crop needs."""

    n_crops: int

    @property
    @abstractmethod
    def n_requests(self) -> int:
        """How many distinct requests the crops need together."""

    @abstractmethod
    def iter_requests(self) -> Iterator[TileRequest]:
        """The distinct requests, each once (built as they are iterated)."""

    def requests(self) -> list[TileRequest]:
        return list(self.iter_requests())

    def keys(self) -> list[str]:
        """The distinct request keys."""
        return [r.key for r in self.iter_requests()]

    @abstractmethod
    def crop_keys(self, i: int) -> list[str]:
        """The keys crop ``i`` needs, in :meth:`TileSource.requests_for`'s order."""

    @abstractmethod
    def complete(self, have: Collection[str]) -> np.ndarray:
        """bool [n_crops]: whether every request of each crop is among the keys ``have``."""

    @abstractmethod
    def subset(self, keep: np.ndarray) -> CropRequests:
        """The plan of the crops where the bool mask ``keep`` is true (their distinct requests only)."""


class TileGridRequests(CropRequests):
    """Crops mosaicked from XYZ tiles: crop ``i`` needs tiles ``tx0[i]..tx1[i]`` x ``ty0[i]..ty1[i]``
    (inclusive) at ``zoom``; ``request(tile)`` makes the request of one tile, ``key(tile)`` its key."""

    def __init__(self, zoom: int, tx0: np.ndarray, ty0: np.ndarray, tx1: np.ndarray, ty1: np.ndarray,
                 request: Callable[[mercantile.Tile], TileRequest], key: Callable[[mercantile.Tile], str]) -> None:
        self.zoom = zoom
        self.tx0, self.ty0, self.tx1, self.ty1 = (np.asarray(a, dtype=np.int64) for a in (tx0, ty0, tx1, ty1))
        self.n_crops = len(self.tx0)
        self._request = request
        self._key = key
        self._ids: np.ndarray | None = None

    def _per_offset(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(crop indices, tile ids) for each offset (dx, dy) within the crops' rectangles: crop i's tiles
        are the ids at its index over all offsets (a crop spans at most a few tiles each way)."""
        nx = self.tx1 - self.tx0
        ny = self.ty1 - self.ty0
        for dy in range(int(ny.max(initial=-1)) + 1):
            for dx in range(int(nx.max(initial=-1)) + 1):
                idx = np.flatnonzero((dx <= nx) & (dy <= ny))
                yield idx, pack_tiles(self.tx0[idx] + dx, self.ty0[idx] + dy)

    @property
    def ids(self) -> np.ndarray:
        """The distinct tile ids (:func:`pack_tiles`), sorted: row-major, north-west first."""
        if self._ids is None:
            parts = [np.unique(ids) for _, ids in self._per_offset()]
            self._ids = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
        return self._ids

    @property
    def n_requests(self) -> int:
        return len(self.ids)

    def tiles(self) -> Iterator[mercantile.Tile]:
        tx, ty = unpack_tiles(self.ids)
        for x, y in zip(tx.tolist(), ty.tolist()):
            yield mercantile.Tile(x, y, self.zoom)

    def iter_requests(self) -> Iterator[TileRequest]:
        return (self._request(t) for t in self.tiles())

    def keys(self) -> list[str]:
        return [self._key(t) for t in self.tiles()]

    def crop_keys(self, i: int) -> list[str]:
        return [self._key(mercantile.Tile(tx, ty, self.zoom))
                for ty in range(int(self.ty0[i]), int(self.ty1[i]) + 1)
                for tx in range(int(self.tx0[i]), int(self.tx1[i]) + 1)]

    def complete(self, have: Collection[str]) -> np.ndarray:
        present = np.fromiter((self._key(t) in have for t in self.tiles()), dtype=bool, count=self.n_requests)
        ok = np.ones(self.n_crops, dtype=bool)
        for idx, ids in self._per_offset():
            ok[idx] &= present[np.searchsorted(self.ids, ids)]
        return ok

    def subset(self, keep: np.ndarray) -> TileGridRequests:
        keep = np.asarray(keep, dtype=bool)
        return TileGridRequests(self.zoom, self.tx0[keep], self.ty0[keep], self.tx1[keep], self.ty1[keep],
                                self._request, self._key)


class PerCropRequests(CropRequests):
    """Crops whose requests :meth:`TileSource.requests_for` gives one crop at a time (google, wms: one
    request per crop, unless two crops share a centre)."""

    def __init__(self, per_crop: list[list[TileRequest]]) -> None:
        self.n_crops = len(per_crop)
        self._crop_keys = [[r.key for r in rs] for rs in per_crop]
        self._unique = {r.key: r for rs in per_crop for r in rs}

    @classmethod
    def ask(cls, requests_for: Callable[[float, float], list[TileRequest]], lat: np.ndarray,
            lon: np.ndarray) -> PerCropRequests:
        return cls([requests_for(a, b) for a, b in zip(np.asarray(lat, dtype=float).tolist(),
                                                        np.asarray(lon, dtype=float).tolist())])

    @property
    def n_requests(self) -> int:
        return len(self._unique)

    def iter_requests(self) -> Iterator[TileRequest]:
        return iter(self._unique.values())

    def crop_keys(self, i: int) -> list[str]:
        return list(self._crop_keys[i])

    def complete(self, have: Collection[str]) -> np.ndarray:
        return np.fromiter((all(k in have for k in ks) for ks in self._crop_keys), dtype=bool, count=self.n_crops)

    def subset(self, keep: np.ndarray) -> PerCropRequests:
        out = PerCropRequests([])
        out._crop_keys = [ks for ks, k in zip(self._crop_keys, np.asarray(keep, dtype=bool).tolist()) if k]
        out.n_crops = len(out._crop_keys)
        out._unique = {k: self._unique[k] for ks in out._crop_keys for k in ks}
        return out
