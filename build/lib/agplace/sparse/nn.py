"""Feature-wise layers, per-item global pooling and per-item broadcasts for SparseTensors.

Pooling returns one vector per batch item, [B, C]; an item without voxels pools to zeros (average,
max and GeM alike), a defined value with a finite gradient, so a batch with a dropped LiDAR trains.
Sums use native ``index_add_`` and the max uses native ``scatter_reduce_('amax')``: on the benchmark CPU
they were as fast as (sum) or 8-60x faster than (max) torch-scatter, see benchmarks/results/sparse_conv.json.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from agplace.precision import at_least_float32
from agplace.sparse.tensor import SparseTensor


class FeatureWise(nn.Module):
    """Applies a module to the feature rows [N, C] and keeps the coordinates (and their cache)."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feats(self.module(x.feats))


class SparseBatchNorm(nn.Module):
    """``BatchNorm1d`` over all voxels of the batch (as MinkowskiBatchNorm).

    Fewer than two voxels in training (e.g. a batch whose clouds are all empty but one tiny one) have no
    batch statistics; they are normalised with the running statistics instead of raising.
    """

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if len(x) < 2 and self.training:
            bn = self.bn
            feats = nn.functional.batch_norm(
                x.feats, bn.running_mean, bn.running_var, bn.weight, bn.bias, training=False, eps=bn.eps
            )
            return x.replace_feats(feats)
        return x.replace_feats(self.bn(x.feats))


class SparseReLU(FeatureWise):
    def __init__(self, inplace: bool = False) -> None:
        super().__init__(nn.ReLU(inplace=inplace))


class SparseLinear(FeatureWise):
    """A per-voxel ``nn.Linear`` (same as a kernel-1 conv, with the bias by default)."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__(nn.Linear(in_features, out_features, bias=bias))


def _counts(x: SparseTensor, dtype: torch.dtype) -> Tensor:
    return torch.bincount(x.batch_index, minlength=x.batch_size).to(dtype)


def _sum(x: SparseTensor, feats: Tensor) -> Tensor:
    return feats.new_zeros(x.batch_size, feats.shape[1]).index_add(0, x.batch_index, feats)


def global_sum_pool(x: SparseTensor) -> Tensor:
    """Per-item sum of features, [B, C], in float32 at least (a sum outgrows half precision)."""
    return _sum(x, at_least_float32(x.feats))


def global_avg_pool(x: SparseTensor) -> Tensor:
    """Per-item mean of features, [B, C], in the features' dtype (computed in float32 at least); zeros for
    an empty item."""
    feats = at_least_float32(x.feats)
    return (_sum(x, feats) / _counts(x, feats.dtype).clamp(min=1)[:, None]).to(x.feats.dtype)


def global_max_pool(x: SparseTensor) -> Tensor:
    """Per-item max of features, [B, C]; zeros for an empty item (ties share the gradient)."""
    out = x.feats.new_zeros(x.batch_size, x.num_channels)
    index = x.batch_index[:, None].expand(-1, x.num_channels)
    return out.scatter_reduce(0, index, x.feats, reduce="amax", include_self=False)


def gem_pool(x: SparseTensor, p: Tensor | float, eps: float = 1e-6) -> Tensor:
    """Generalised mean ``(mean clamp(f, eps)^p)^(1/p)`` per item, [B, C], in the features' dtype (computed
    in float32 at least, as :func:`agplace.models.pooling.gem2d`: ``f^3`` overflows float16); zeros for an
    empty item."""
    feats = at_least_float32(x.feats)
    powered = feats.clamp(min=eps).pow(p)
    counts = _counts(x, feats.dtype)[:, None]
    mean = _sum(x, powered) / counts.clamp(min=1)
    present = counts > 0
    # An empty item would give 0^(1/p), whose gradient w.r.t. p is NaN: evaluate it at 1 and mask it.
    root = torch.where(present, mean, torch.ones_like(mean)).pow(1.0 / p)
    return torch.where(present, root, torch.zeros_like(root)).to(x.feats.dtype)


def grid_cells(x: SparseTensor, grid: int, half_width: float) -> Tensor:
    """Cell of each voxel in a ``grid`` x ``grid`` partition of the square [-half_width, half_width]^2
    (x east, y north, in input-voxel units, centred on the sensor), int64 [N] in ``[0, grid^2)``.

    Cells are numbered row-major from the north-west corner, rows north to south and columns west to
    east: a north-up image's order, so cell k of a cloud and cell k of its aerial tile cover the same
    ground. Voxels outside the square fall into the nearest border cell.
    """
    if grid < 1:
        raise ValueError(f"grid must be >= 1, got {grid}")
    if not half_width > 0:
        raise ValueError(f"half_width must be positive, got {half_width}")
    s = x.stride
    centre = x.coords[:, 1:3].to(torch.float64) * s + 0.5 * s  # voxel centres, input-voxel units
    cell = ((centre + half_width) * (grid / (2.0 * half_width))).floor().long().clamp(0, grid - 1)
    row = grid - 1 - cell[:, 1]
    return row * grid + cell[:, 0]


def grid_avg_pool(x: SparseTensor, grid: int, half_width: float) -> Tensor:
    """Mean of the features per item and ground cell (:func:`grid_cells`), [B, C * grid^2].

    The output is the [B, C, grid, grid] map (a north-up image's layout) flattened; an empty cell is
    zeros. ``grid=1`` is :func:`global_avg_pool`. Global pooling forgets where around the vehicle a
    structure is; a coarse grid keeps the layout that an aerial tile shows.
    """
    cells = grid * grid
    index = x.batch_index * cells + grid_cells(x, grid, half_width)
    feats = at_least_float32(x.feats)  # float32 at least, as global_avg_pool; the result in the features' dtype
    sums = feats.new_zeros(x.batch_size * cells, x.num_channels).index_add(0, index, feats)
    counts = torch.bincount(index, minlength=x.batch_size * cells).to(feats.dtype)
    means = (sums / counts.clamp(min=1)[:, None]).to(x.feats.dtype)  # [B * cells, C]
    return means.view(x.batch_size, cells, x.num_channels).transpose(1, 2).reshape(x.batch_size, -1)


class GlobalAvgPool(nn.Module):
    def forward(self, x: SparseTensor) -> Tensor:
        return global_avg_pool(x)


class GlobalMaxPool(nn.Module):
    def forward(self, x: SparseTensor) -> Tensor:
        return global_max_pool(x)


class GeM(nn.Module):
    """GeM pooling over the voxels of each item with a learnable exponent p (MinkLoc's aggregator)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6, learn_p: bool = True) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)), requires_grad=learn_p)
        self.eps = eps

    def forward(self, x: SparseTensor) -> Tensor:
        return gem_pool(x, self.p, self.eps)

    def extra_repr(self) -> str:
        return f"p={float(self.p.detach()):.3f}, eps={self.eps}"


def _per_item(x: SparseTensor, v: Tensor) -> Tensor:
    if v.ndim != 2 or v.shape[0] != x.batch_size or v.shape[1] not in (1, x.num_channels):
        raise ValueError(
            f"broadcast needs one vector per batch item, [B={x.batch_size}, C={x.num_channels} or 1], "
            f"got shape {tuple(v.shape)}"
        )
    return v.index_select(0, x.batch_index)


def broadcast_add(x: SparseTensor, v: Tensor) -> SparseTensor:
    """Adds item b's vector ``v[b]`` ([B, C] or [B, 1]) to every voxel of item b."""
    return x.replace_feats(x.feats + _per_item(x, v))


def broadcast_mul(x: SparseTensor, v: Tensor) -> SparseTensor:
    """Multiplies every voxel of item b by ``v[b]`` ([B, C] or [B, 1])."""
    return x.replace_feats(x.feats * _per_item(x, v))
