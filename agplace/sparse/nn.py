"""Feature-wise layers, per-item global pooling and per-item broadcasts for SparseTensors.

Pooling returns one vector per batch item, [B, C]; an item without voxels pools to zeros (average,
max and GeM alike), a defined value with a finite gradient, so a batch with a dropped LiDAR trains.
Sums use native ``index_add_`` and the max uses native ``scatter_reduce_('amax')``: on the benchmark CPU
they were as fast as (sum) or 8-60x faster than (max) torch-scatter, see benchmarks/results/sparse_conv.json.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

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


def _counts(x: SparseTensor) -> Tensor:
    return torch.bincount(x.batch_index, minlength=x.batch_size).to(x.feats.dtype)


def global_sum_pool(x: SparseTensor) -> Tensor:
    """Per-item sum of features, [B, C]."""
    out = x.feats.new_zeros(x.batch_size, x.num_channels)
    return out.index_add(0, x.batch_index, x.feats)


def global_avg_pool(x: SparseTensor) -> Tensor:
    """Per-item mean of features, [B, C]; zeros for an empty item."""
    return global_sum_pool(x) / _counts(x).clamp(min=1)[:, None]


def global_max_pool(x: SparseTensor) -> Tensor:
    """Per-item max of features, [B, C]; zeros for an empty item (ties share the gradient)."""
    out = x.feats.new_zeros(x.batch_size, x.num_channels)
    index = x.batch_index[:, None].expand(-1, x.num_channels)
    return out.scatter_reduce(0, index, x.feats, reduce="amax", include_self=False)


def gem_pool(x: SparseTensor, p: Tensor | float, eps: float = 1e-6) -> Tensor:
    """Generalised mean ``(mean clamp(f, eps)^p)^(1/p)`` per item, [B, C]; zeros for an empty item."""
    powered = x.replace_feats(x.feats.clamp(min=eps).pow(p))
    counts = _counts(x)[:, None]
    mean = global_sum_pool(powered) / counts.clamp(min=1)
    present = counts > 0
    # An empty item would give 0^(1/p), whose gradient w.r.t. p is NaN: evaluate it at 1 and mask it.
    root = torch.where(present, mean, torch.ones_like(mean)).pow(1.0 / p)
    return torch.where(present, root, torch.zeros_like(root))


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
