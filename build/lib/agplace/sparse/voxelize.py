"""Point clouds to a SparseTensor: quantise, merge points that share a voxel (mean features).

Output rows are in ascending (batch, x, y, z) order and, within a voxel, points are summed in a fixed
order (sorted by their feature values), so the result is bitwise independent of the point order: a
shuffled cloud gives the same tensor. Non-finite points are dropped; an empty (or all-NaN) cloud is a
valid batch item with no voxels.

The whole batch is merged at once, with no loop per cloud and no sort per feature column (issue 13;
the same output bit for bit as the earlier per-cloud version, timed against it in
benchmarks/sparse_conv.py): voxel keys pack the batch index, distinct keys come from an occupancy table
over the key space (no sort), and the points are sorted once, by (voxel, first feature column), the
rare rows tied there then by the remaining columns (:func:`agplace.sparse.lexsort.lexsort`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from agplace.sparse.keys import CoordIndex, KeyPacker
from agplace.sparse.lexsort import lexsort
from agplace.sparse.manager import CoordinateManager
from agplace.sparse.tensor import SparseTensor

VOXEL_FEATURES = ("ones", "reflectance", "offset", "position")
"""Feature names: ``ones`` (1 column), ``reflectance`` (the point's 4th column, mean per voxel),
``offset`` (3 columns: mean point position in the voxel relative to its centre, in voxel units, in
[-0.5, 0.5)), ``position`` (3 columns: mean point position in metres divided by
:data:`POSITION_SCALE`, i.e. where the voxel lies relative to the sensor: convolutions and global
pooling are translation-invariant and cannot tell it otherwise)."""

POSITION_SCALE = 10.0
"""Metres per unit of the ``position`` feature (a scan's extent is tens of metres)."""

_MAX_ABS_COORD = 2**40
_TABLE_LIMIT = 1 << 24  # largest key space merged through an occupancy table (1 byte per key) ...
_TABLE_PER_POINT = 16  # ... and at most this many keys per point (a sparse batch sorts faster)
_EXACT_FLOAT = 2**53  # integers below this are exact in float64


def _width(feature: str) -> int:
    """Feature columns of one feature name (3 for the vector features, else 1)."""
    return 3 if feature in ("offset", "position") else 1


def feature_width(features: Sequence[str]) -> int:
    """Number of feature columns ``voxelize`` produces for ``features`` (what the backbone's
    ``in_channels`` must be)."""
    return sum(_width(f) for f in features)


def _as_clouds(points: Tensor | Sequence[Tensor]) -> list[Tensor]:
    if isinstance(points, Tensor):
        if points.ndim == 2:
            return [points]
        if points.ndim == 3:
            return list(points.unbind(0))
        raise ValueError(
            f"points must be [N, D] (one cloud), [B, N, D] (a batch) or a list of [N_i, D], "
            f"got shape {tuple(points.shape)}"
        )
    clouds = list(points)
    if not clouds:
        raise ValueError(
            "voxelize needs at least one point cloud (an empty cloud is fine, an empty list is not)"
        )
    for i, cloud in enumerate(clouds):
        if not isinstance(cloud, Tensor) or cloud.ndim != 2:
            shape = tuple(cloud.shape) if isinstance(cloud, Tensor) else type(cloud).__name__
            raise ValueError(f"point cloud {i} must be a tensor [N, D] with D >= 3, got {shape}")
    return clouds


def voxelize(
    points: Tensor | Sequence[Tensor],
    voxel_size: float,
    features: Sequence[str] = ("ones",),
    device: torch.device | str | None = None,
) -> SparseTensor:
    """Quantises point clouds into one batched SparseTensor.

    Args:
        points: a list of clouds [N_i, D] (or one cloud [N, D], or a batch [B, N, D]; NaN rows pad it),
            columns x, y, z (metres) and optionally reflectance.
        voxel_size: voxel edge in metres; voxel coordinate = ``floor(xyz / voxel_size)``.
        features: feature columns, in order, from :data:`VOXEL_FEATURES`.
        device: where the result lives (default: the device of the first cloud).

    Returns:
        SparseTensor with coords int64 [M, 4] and feats float32 [M, F], stride 1, batch size B.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    features = tuple(features)
    if not features:
        raise ValueError("voxelize needs at least one feature column")
    unknown = [f for f in features if f not in VOXEL_FEATURES]
    if unknown:
        raise ValueError(f"unknown voxel features {unknown}; choose from {VOXEL_FEATURES}")
    clouds = _as_clouds(points)
    need_cols = 4 if "reflectance" in features else 3
    for i, cloud in enumerate(clouds):
        if cloud.shape[1] < need_cols:
            raise ValueError(
                f"point cloud {i} has shape {tuple(cloud.shape)}; features {features} need at least "
                f"{need_cols} columns (x, y, z{', reflectance' if need_cols == 4 else ''})"
            )
    # the caller's torch.device object itself where it is one (agplace.device_audit follows device objects)
    device = (device if isinstance(device, torch.device) else torch.device(device)) if device is not None \
        else clouds[0].device
    batch_size = len(clouds)

    p, counts = _stack_finite(clouds, need_cols, device)
    packer, keys = _voxel_keys(p, counts, voxel_size, batch_size)
    sources = _sources(features)
    unique_keys, voxel = _unique(keys, packer.space, need_inverse=bool(sources))
    del keys
    feats = torch.ones(unique_keys.numel(), feature_width(features), dtype=torch.float32, device=device)
    if sources and unique_keys.numel():  # "ones" columns average to exactly 1
        means = _voxel_means(p, voxel, unique_keys.numel(), sources, voxel_size)
        column = 0
        for name in features:
            if name != "ones":
                for axis in range(_width(name)):
                    feats[:, column + axis] = means[:, sources.index((name, axis))]
            column += _width(name)
    voxel_coords = packer.unpack(unique_keys)
    manager = CoordinateManager(batch_size)
    key = manager.add(voxel_coords, 1, CoordIndex.from_sorted_keys(packer, unique_keys))
    return SparseTensor(voxel_coords, feats, manager=manager, coord_key=key)


def _stack_finite(clouds: list[Tensor], need_cols: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """All clouds' first ``need_cols`` columns in one tensor [P, need_cols] without non-finite rows, and
    the rows kept per cloud, int64 [B]. float32 when every cloud is float32 (its order codes need only
    32 bits), else float64 (exactly the values every dtype converts to)."""
    parts = [cloud[:, :need_cols].to(device) for cloud in clouds]
    dtype = torch.float32 if all(c.dtype == torch.float32 for c in parts) else torch.float64
    p = torch.cat([c.to(dtype) for c in parts], dim=0)
    counts = torch.tensor([c.shape[0] for c in parts], dtype=torch.long, device=device)
    # One reduction settles the common all-finite case (no float64 sum of float32 values overflows;
    # a float64 one that does merely takes the row-by-row test).
    if bool(torch.isfinite(p.sum(dtype=torch.float64))):
        return p, counts
    finite = torch.isfinite(p[:, 0])
    for col in range(1, need_cols):  # column by column: .all(dim=1) over 3 columns is far slower
        finite &= torch.isfinite(p[:, col])
    batch = torch.repeat_interleave(torch.arange(len(parts), device=device), counts)
    return p[finite], torch.bincount(batch[finite], minlength=len(parts))


def _voxel_keys(p: Tensor, counts: Tensor, voxel_size: float, batch_size: int) -> tuple[KeyPacker, Tensor]:
    """Packed keys int64 [P] of the points' voxels ``floor(xyz / voxel_size)`` (computed in float64), and
    their KeyPacker, the same as that of the voxel coordinates (per-item minimum, shared extent).

    p: points [P, D] float32 or float64, clouds contiguous; counts: int64 [B] rows per cloud.
    """
    device = p.device
    vox = p[:, :3].to(torch.float64, copy=True)
    vox.div_(voxel_size).floor_()
    present = torch.nonzero(counts).squeeze(1)
    largest = 0
    corners = torch.zeros(0, 4, dtype=torch.long, device=device)
    if present.numel():
        lo = torch.segment_reduce(vox, "min", lengths=counts, axis=0)[present]
        hi = torch.segment_reduce(vox, "max", lengths=counts, axis=0)[present]
        extreme = max(-float(lo.min()), float(hi.max()))
        if extreme > _MAX_ABS_COORD:
            raise ValueError(f"voxel coordinates exceed +-2^40 (max |xyz| / voxel_size = {extreme:.3g})")
        largest = int(extreme)
        corners = torch.cat([torch.cat([present, present])[:, None], torch.cat([lo, hi]).long()], dim=1)
    packer = KeyPacker(corners, batch_size, margin=2)  # each item's two corners span its box
    # key = vox . w + base[b] with base[b] = b * w0 - mins[b] . w: exact in float64 while every partial
    # sum stays below 2^53, as it does for scans; city-wide extents take the int64 path.
    w = packer.weights[1:]
    base = torch.arange(batch_size, device=device) * packer.weights[0] - (packer.mins * w).sum(dim=1)
    if largest * int(w.sum()) + int(base.abs().max()) < _EXACT_FLOAT:
        keys = torch.mv(vox, w.to(torch.float64))
        keys += torch.repeat_interleave(base.to(torch.float64), counts)
        return packer, keys.long()
    batch = torch.repeat_interleave(torch.arange(batch_size, device=device), counts)
    return packer, packer.pack_split(batch, vox.long())


def _unique(keys: Tensor, space: int, need_inverse: bool) -> tuple[Tensor, Tensor | None]:
    """Sorted distinct keys int64 [M] and, if asked, each point's voxel (row among them), int64 [P].

    A key space up to ``_TABLE_LIMIT`` and ``_TABLE_PER_POINT`` keys per point goes through an occupancy
    table (O(space + P), no sort); a wider one through ``torch.unique`` (a sort).
    """
    if space > min(_TABLE_LIMIT, _TABLE_PER_POINT * keys.numel()):
        if need_inverse:
            return torch.unique(keys, sorted=True, return_inverse=True)
        return torch.unique(keys, sorted=True), None
    occupied = torch.zeros(space, dtype=torch.bool, device=keys.device)
    occupied[keys] = True
    unique_keys = occupied.nonzero().squeeze(1)
    if not need_inverse:
        return unique_keys, None
    rank = torch.cumsum(occupied, dim=0, dtype=torch.int32)
    return unique_keys, rank[keys].long() - 1


def _sources(features: tuple[str, ...]) -> list[tuple[str, int]]:
    """Distinct non-constant feature columns as (name, axis; 0 for reflectance), in output order (a
    repeated one adds nothing to the order)."""
    out: list[tuple[str, int]] = []
    for name in features:
        if name != "ones":
            for axis in range(_width(name)):
                if (name, axis) not in out:
                    out.append((name, axis))
    return out


def _values(p64: Tensor, name: str, axes: slice, voxel_size: float) -> Tensor:
    """Per-point values float64 [P, len(axes)] of one feature's columns ``axes`` (reflectance: its one
    column, ``slice(0, 1)``), from points float64 [P, D]."""
    if name == "reflectance":
        return p64[:, 3:4]
    if name == "position":
        return p64[:, axes] / POSITION_SCALE
    scaled = p64[:, axes] / voxel_size
    return scaled - torch.floor(scaled) - 0.5  # "offset"


def _blocks(sources: list[tuple[str, int]]) -> list[tuple[str, slice]]:
    """``sources`` as runs of one feature's consecutive axes, each computed in one tensor op."""
    out: list[tuple[str, slice]] = []
    for name, axis in sources:
        if out and out[-1][0] == name and out[-1][1].stop == axis:
            out[-1] = (name, slice(out[-1][1].start, axis + 1))
        else:
            out.append((name, slice(axis, axis + 1)))
    return out


def _order_column(p: Tensor, source: tuple[str, int], voxel_size: float) -> Tensor:
    """The column [P] whose order is that of one feature column's values. Reflectance and position are
    the input value times a positive constant, which keeps distinct float32 inputs distinct and in order,
    so float32 points are ordered by their own 32-bit values (a cheaper sort code); offsets, and every
    column of float64 points, by the float64 values themselves."""
    name, axis = source
    if p.dtype == torch.float32 and name != "offset":
        return p[:, 3 if name == "reflectance" else axis]
    return _values(p.to(torch.float64), name, slice(axis, axis + 1), voxel_size)[:, 0]


def _voxel_means(
    p: Tensor, voxel: Tensor, n_voxels: int, sources: list[tuple[str, int]], voxel_size: float
) -> Tensor:
    """Per-voxel means float32 [M, S] of the feature columns ``sources``, each voxel's points summed in
    ascending (feature column 0, 1, ...) order, in float64.

    p: points [P, D]; voxel: int64 [P] each point's voxel in [0, M).
    """
    if voxel.numel() == n_voxels:  # one point per voxel (e.g. clouds pre-averaged on this grid)
        means = torch.empty(n_voxels, len(sources), dtype=torch.float64, device=p.device)
        means[voxel] = _stacked_values(p.to(torch.float64), sources, voxel_size) + 0.0  # as (0 + v) / 1
        return means.to(torch.float32)
    order = lexsort(voxel, n_voxels, [_order_column(p, source, voxel_size) for source in sources])
    values = _stacked_values(p[order].to(torch.float64), sources, voxel_size)
    lengths = torch.bincount(voxel, minlength=n_voxels)
    return torch.segment_reduce(values, "mean", lengths=lengths, axis=0).to(torch.float32)


def _stacked_values(p64: Tensor, sources: list[tuple[str, int]], voxel_size: float) -> Tensor:
    """Per-point values float64 [P, S] of the feature columns ``sources``, from points float64 [P, D]."""
    values = [_values(p64, name, axes, voxel_size) for name, axes in _blocks(sources)]
    return values[0] if len(values) == 1 else torch.cat(values, dim=1)
