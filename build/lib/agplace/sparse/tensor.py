"""SparseTensor: active voxel coordinates, their features, and the shared coordinate manager."""

from __future__ import annotations

import torch
from torch import Tensor

from agplace.sparse.manager import CoordinateManager


class SparseTensor:
    """A batch of sparse voxel grids.

    Args:
        coords: int [N, 4] (batch, x, y, z) in units of this tensor's voxels (a stride-``s`` tensor's
            coordinate ``x`` covers input voxels ``[s x, s x + s)``); unique rows; stored as int64.
        feats: float [N, C], row ``i`` belongs to ``coords[i]``.
        batch_size: number of items B; defaults to ``max(batch) + 1`` (give it when trailing items are empty).
        stride: tensor stride relative to the input voxel grid (default 1).
        manager: coordinate manager to register with (a new one when None).
        coord_key: a coordinate set already registered with ``manager`` (what layers pass): ``coords`` must
            be that set (``manager.coords(coord_key)``) and ``stride`` / ``batch_size``, when given, the
            manager's; anything else is an error rather than silently replaced.

    Tensors derived by layers share ``manager`` and, where the coordinates are the same, ``coord_key``;
    that is what lets kernel maps be built once and reused.
    """

    def __init__(
        self,
        coords: Tensor,
        feats: Tensor,
        batch_size: int | None = None,
        stride: int | None = None,
        manager: CoordinateManager | None = None,
        *,
        coord_key: int | None = None,
    ) -> None:
        if coord_key is not None:
            if manager is None:
                raise ValueError("coord_key needs the manager it belongs to")
            held, held_stride = manager.coords(coord_key), manager.stride(coord_key)
            if coords is not held and (coords.shape != held.shape or not torch.equal(coords.to(held), held)):
                raise ValueError(f"coords (shape {tuple(coords.shape)}) are not the coordinate set {coord_key} of the "
                                 "manager: pass manager.coords(coord_key), or no coord_key to register new ones")
            if stride is not None and stride != held_stride:
                raise ValueError(f"stride {stride} differs from coordinate set {coord_key}'s stride {held_stride}")
            if batch_size is not None and batch_size != manager.batch_size:
                raise ValueError(f"batch_size {batch_size} differs from the manager's {manager.batch_size}")
            coords, stride = held, held_stride
        else:
            stride = 1 if stride is None else stride
            if coords.ndim != 2 or coords.shape[1] != 4:
                raise ValueError(
                    f"coords must be int [N, 4] (batch, x, y, z), got shape {tuple(coords.shape)}"
                )
            if coords.dtype.is_floating_point or coords.dtype == torch.bool:
                raise ValueError(f"coords must be an integer tensor, got {coords.dtype}")
            coords = coords.long()
            if manager is None:
                if batch_size is None:
                    batch_size = int(coords[:, 0].max()) + 1 if coords.shape[0] else 1
                manager = CoordinateManager(batch_size)
            elif batch_size is not None and batch_size != manager.batch_size:
                raise ValueError(f"batch_size {batch_size} differs from the manager's {manager.batch_size}")
            if coords.shape[0] and (
                int(coords[:, 0].min()) < 0 or int(coords[:, 0].max()) >= manager.batch_size
            ):
                raise ValueError(f"batch indices must lie in [0, {manager.batch_size})")
            coord_key = manager.add(coords, stride)
        if feats.ndim != 2 or feats.shape[0] != coords.shape[0]:
            raise ValueError(
                f"feats must be [N, C] with N = {coords.shape[0]} rows, got shape {tuple(feats.shape)}"
            )
        self.coords = coords
        self.feats = feats
        self.manager = manager
        self.coord_key = coord_key
        self.stride = stride

    # ----- derived tensors -------------------------------------------------------------------------
    def replace_feats(self, feats: Tensor) -> SparseTensor:
        """Same coordinates (and cache entries), new features [N, C']."""
        return SparseTensor(self.coords, feats, manager=self.manager, coord_key=self.coord_key)

    def same_coords(self, other: SparseTensor) -> bool:
        return self.manager is other.manager and self.coord_key == other.coord_key

    def __add__(self, other: SparseTensor) -> SparseTensor:
        if not isinstance(other, SparseTensor):
            return NotImplemented
        if not self.same_coords(other):
            raise ValueError(
                "adding sparse tensors needs the same coordinate set (same manager and coord_key)"
            )
        return self.replace_feats(self.feats + other.feats)

    # ----- batch helpers ---------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.manager.batch_size

    @property
    def batch_index(self) -> Tensor:
        """Batch item of each row, int64 [N]."""
        return self.coords[:, 0]

    @property
    def num_channels(self) -> int:
        return int(self.feats.shape[1])

    @property
    def device(self) -> torch.device:
        return self.feats.device

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def counts(self) -> Tensor:
        """Rows per batch item, int64 [B]."""
        return torch.bincount(self.batch_index, minlength=self.batch_size)

    def item(self, i: int) -> tuple[Tensor, Tensor]:
        """Batch item ``i`` as (xyz int64 [N_i, 3], feats [N_i, C]); empty tensors for an empty item."""
        if not 0 <= i < self.batch_size:
            raise IndexError(f"batch item {i} out of range for batch size {self.batch_size}")
        mask = self.batch_index == i
        return self.coords[mask, 1:], self.feats[mask]

    def decompose(self) -> list[tuple[Tensor, Tensor]]:
        """Every batch item as (xyz, feats), see :meth:`item`."""
        return [self.item(i) for i in range(self.batch_size)]

    def to(self, device: torch.device | str) -> SparseTensor:
        """Copy to a device (with a fresh manager there)."""
        return SparseTensor(
            self.coords.to(device), self.feats.to(device), batch_size=self.batch_size, stride=self.stride
        )

    def to_dense(self, shape: tuple[int, int, int] | None = None, origin: Tensor | None = None) -> Tensor:
        """Zero-filled dense grid [B, C, X, Y, Z] for tests and small visualisations.

        ``origin`` (int [3], default: the minimum coordinate) maps to index 0; ``shape`` defaults to the
        bounding box. Coordinates outside the grid raise.
        """
        xyz = self.coords[:, 1:]
        if origin is None:
            origin = (
                xyz.min(dim=0).values if len(self) else torch.zeros(3, dtype=torch.long, device=xyz.device)
            )
        local = xyz - origin.to(xyz.device).long()
        if shape is None:
            shape = tuple(int(v) + 1 for v in local.max(dim=0).values) if len(self) else (1, 1, 1)
        if len(self) and (
            bool((local < 0).any()) or any(int(local[:, d].max()) >= shape[d] for d in range(3))
        ):
            raise ValueError(
                f"coordinates fall outside the dense grid of shape {shape} at origin {origin.tolist()}"
            )
        dense = self.feats.new_zeros(self.batch_size, shape[0], shape[1], shape[2], self.num_channels)
        dense[self.batch_index, local[:, 0], local[:, 1], local[:, 2]] = self.feats
        return dense.permute(0, 4, 1, 2, 3)

    def __repr__(self) -> str:
        return (
            f"SparseTensor(rows={len(self)}, channels={self.num_channels}, batch_size={self.batch_size}, "
            f"stride={self.stride}, device={self.device})"
        )
