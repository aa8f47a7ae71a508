"""Coordinate manager: the cache shared by every SparseTensor derived from one input.

Coordinate sets get integer ids; their sorted-key indices, downsampled sets and kernel maps are built on
first use and reused by every later layer, so a network with five 3x3x3 convs on one level searches its
neighbours once. A manager lives as long as the tensors of one batch do; nothing is global.
"""

from __future__ import annotations

import torch
from torch import Tensor

from agplace.sparse.kernel_map import KernelMap, downsample_coords, strided_map, submanifold_map
from agplace.sparse.keys import CoordIndex


class CoordinateManager:
    """Owns coordinate sets (int64 [N, 4] with a tensor stride) and the maps between them.

    Args:
        batch_size: number of batch items B shared by all sets (items may be empty).
        margin: packing margin of the key indices: offsets up to this size (2 covers 5x5x5 kernels) use
            the fast key shift, larger ones explicit coordinate queries.
        table_limit: largest key space looked up through a direct table rather than binary search
            (see :class:`CoordIndex`); 0 always uses ``torch.searchsorted``.
    """

    def __init__(self, batch_size: int, margin: int = 2, table_limit: int = 1 << 24) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.margin = int(margin)
        self.table_limit = int(table_limit)
        self._coords: list[Tensor] = []
        self._strides: list[int] = []
        self._index: dict[int, CoordIndex] = {}
        self._down: dict[tuple[int, int], int] = {}
        self._maps: dict[tuple[int, int, int, int, int], KernelMap] = {}

    def add(self, coords: Tensor, stride: int = 1, index: CoordIndex | None = None) -> int:
        """Registers a coordinate set; returns its id."""
        self._coords.append(coords)
        self._strides.append(int(stride))
        key = len(self._coords) - 1
        if index is not None:
            self._index[key] = index
        return key

    def coords(self, key: int) -> Tensor:
        return self._coords[key]

    def stride(self, key: int) -> int:
        return self._strides[key]

    def index(self, key: int) -> CoordIndex:
        """Sorted-key index of a set (built once); raises on duplicate coordinates."""
        if key not in self._index:
            self._index[key] = CoordIndex(self._coords[key], self.batch_size, self.margin, self.table_limit)
        return self._index[key]

    def downsample(self, key: int, stride: int) -> int:
        """Id of ``unique(floor(coords / stride))`` of a set (built once), tensor stride multiplied."""
        cache_key = (key, stride)
        if cache_key not in self._down:
            coords, index = downsample_coords(
                self._coords[key], self.batch_size, stride, self.margin, self.table_limit
            )
            self._down[cache_key] = self.add(coords, self._strides[key] * stride, index)
        return self._down[cache_key]

    def kernel_map(
        self, in_key: int, out_key: int, kernel_size: int, stride: int, dilation: int
    ) -> KernelMap:
        """Map from set ``in_key`` to set ``out_key`` (built once).

        Stride 1 requires ``in_key == out_key`` (submanifold); stride ``s`` maps a fine set to a coarse one.
        """
        cache_key = (in_key, out_key, kernel_size, stride, dilation)
        if cache_key not in self._maps:
            if stride == 1:
                if in_key != out_key:
                    raise ValueError("a stride-1 conv maps a coordinate set onto itself")
                kmap = submanifold_map(self.index(in_key), kernel_size, dilation)
            else:
                kmap = strided_map(self.index(in_key), self.index(out_key), kernel_size, stride, dilation)
            self.index(in_key).release_table()
            self.index(out_key).release_table()
            self._maps[cache_key] = kmap
        return self._maps[cache_key]

    @property
    def device(self) -> torch.device:
        return self._coords[0].device if self._coords else torch.device("cpu")
