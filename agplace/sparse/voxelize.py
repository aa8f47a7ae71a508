"""Point clouds to a SparseTensor: quantise, merge points that share a voxel (mean features).

Output rows are in ascending (batch, x, y, z) order and, within a voxel, points are summed in a fixed
order (sorted by their feature values), so the result is bitwise independent of the point order: a
shuffled cloud gives the same tensor. Non-finite points are dropped; an empty (or all-NaN) cloud is a
valid batch item with no voxels.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from agplace.sparse.keys import CoordIndex, KeyPacker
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


def _width(feature: str) -> int:
    """Feature columns of one feature name (3 for the vector features, else 1)."""
    return 3 if feature in ("offset", "position") else 1


def feature_width(features: Sequence[str]) -> int:
    """Number of feature columns ``voxelize`` produces for ``features`` (what the backbone's
    ``in_channels`` must be)."""
    return sum(_width(f) for f in features)


def _column_feature(features: tuple[str, ...], column: int) -> int:
    """Index in ``features`` of the feature that produces feature column ``column``."""
    widths = [_width(f) for f in features]
    for i, w in enumerate(widths):
        if column < w:
            return i
        column -= w
    raise IndexError(column)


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
    device = torch.device(device) if device is not None else clouds[0].device
    batch_size = len(clouds)

    pts, batch = [], []
    for i, cloud in enumerate(clouds):
        cloud = cloud[:, :need_cols].to(device)
        cloud = cloud[torch.isfinite(cloud).all(dim=1)].to(torch.float64)
        pts.append(cloud)
        batch.append(torch.full((cloud.shape[0],), i, dtype=torch.long, device=device))
    p = torch.cat(pts, dim=0)
    b = torch.cat(batch, dim=0)
    scaled = p[:, :3] / voxel_size
    vox = torch.floor(scaled)
    if p.shape[0] and float(vox.abs().max()) > _MAX_ABS_COORD:
        raise ValueError(
            f"voxel coordinates exceed +-2^40 (max |xyz| / voxel_size = {float(vox.abs().max()):.3g})"
        )
    coords = torch.cat([b[:, None], vox.long()], dim=1)

    cols = []
    for name in features:
        if name == "ones":
            cols.append(torch.ones_like(p[:, :1]))
        elif name == "reflectance":
            cols.append(p[:, 3:4])
        elif name == "offset":
            cols.append(scaled - vox - 0.5)
        else:  # "position"
            cols.append(p[:, :3] / POSITION_SCALE)
    per_point = torch.cat(cols, dim=1)  # float64 [P, F]

    packer = KeyPacker(coords, batch_size, margin=2)
    keys = packer.pack(coords)
    # Lexicographic order (key, feature columns): the per-voxel sum order no longer depends on input order.
    order = torch.arange(keys.numel(), device=device)
    for c in range(per_point.shape[1] - 1, -1, -1):
        if features[_column_feature(features, c)] != "ones":  # a constant column needs no ordering
            order = order[torch.sort(per_point[order, c], stable=True).indices]
    order = order[torch.sort(keys[order], stable=True).indices]
    keys, per_point = keys[order], per_point[order]
    unique_keys, counts = torch.unique_consecutive(keys, return_counts=True)
    if unique_keys.numel():
        feats = torch.segment_reduce(per_point, "mean", lengths=counts, axis=0)
    else:
        feats = per_point.new_zeros(0, per_point.shape[1])
    voxel_coords = packer.unpack(unique_keys)
    manager = CoordinateManager(batch_size)
    key = manager.add(voxel_coords, 1, CoordIndex.from_sorted_keys(packer, unique_keys))
    return SparseTensor(voxel_coords, feats.to(torch.float32), manager=manager, coord_key=key)
