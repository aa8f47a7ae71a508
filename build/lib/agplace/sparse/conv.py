"""Sparse 3D convolutions on SparseTensors: submanifold, strided (downsampling) and transposed.

Equivalences with dense PyTorch, on the zero-filled grid read at active sites (what the tests check):

- stride 1, odd k: ``F.conv3d(dense, conv.dense_weight(), padding=dilation * (k // 2), dilation=dilation)``
  at the input sites (submanifold: output sites = input sites);
- stride s: ``F.conv3d(dense, conv.dense_weight(), stride=s, padding=dilation * ((k - 1) // 2),
  dilation=dilation)`` at the sites ``unique(floor(x / s))`` (grid origin a multiple of s);
- transposed stride s onto a given finer set: ``F.conv_transpose3d(dense, conv.dense_weight(), stride=s,
  padding=dilation * ((k - 1) // 2), dilation=dilation)`` at the finer sites.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from agplace.sparse.conv_ops import pointwise_conv, sparse_conv
from agplace.sparse.tensor import SparseTensor


class _SparseConvBase(nn.Module):
    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, stride: int, dilation: int, bias: bool
    ) -> None:
        super().__init__()
        if min(in_channels, out_channels, kernel_size, stride, dilation) < 1:
            raise ValueError(
                "channels, kernel_size, stride and dilation must be >= 1, got "
                f"{in_channels}, {out_channels}, {kernel_size}, {stride}, {dilation}"
            )
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.stride = stride
        self.dilation = dilation
        # [K, C_in, C_out], K = k^3 offsets in kernel_map order (row-major over x, y, z).
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The init of ``nn.Conv3d``: uniform in +-1/sqrt(fan_in), fan_in = C_in * k^3."""
        bound = 1.0 / math.sqrt(self.in_channels * self.kernel_size**3)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _check_input(self, x: SparseTensor) -> None:
        if x.num_channels != self.in_channels:
            raise ValueError(
                f"{type(self).__name__} expects {self.in_channels} channels, got {x.num_channels}"
            )

    def _finish(self, feats: Tensor) -> Tensor:
        return feats + self.bias if self.bias is not None else feats

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"dilation={self.dilation}, bias={self.bias is not None}"
        )


class SparseConv3d(_SparseConvBase):
    """Sparse 3D conv. Stride 1: submanifold, odd kernels; stride s: output sites ``unique(floor(x / s))``.

    Args:
        in_channels, out_channels: feature widths.
        kernel_size: cubic kernel edge k (1, 3, 5, ... for stride 1; any for stride > 1).
        stride: 1 (submanifold) or the downsampling factor.
        dilation: spacing of the kernel taps.
        bias: add a learnable bias.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
    ) -> None:
        if stride == 1 and kernel_size % 2 == 0:
            raise ValueError(f"a stride-1 (submanifold) conv needs an odd kernel size, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias)

    def dense_weight(self) -> Tensor:
        """The equivalent ``F.conv3d`` weight [out, in, k, k, k] (differentiable view of ``weight``)."""
        k = self.kernel_size
        return self.weight.reshape(k, k, k, self.in_channels, self.out_channels).permute(4, 3, 0, 1, 2)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """x: [N, C_in] at stride t -> [N', C_out] at stride t * s (N' = N for stride 1)."""
        self._check_input(x)
        manager = x.manager
        if self.stride == 1:
            out_key = x.coord_key
            if self.kernel_size == 1:
                return x.replace_feats(self._finish(pointwise_conv(x.feats, self.weight[0])))
        else:
            out_key = manager.downsample(x.coord_key, self.stride)
        kmap = manager.kernel_map(x.coord_key, out_key, self.kernel_size, self.stride, self.dilation)
        feats = self._finish(sparse_conv(x.feats, self.weight, kmap))
        return SparseTensor(manager.coords(out_key), feats, manager=manager, coord_key=out_key)


class SparseConvTranspose3d(_SparseConvBase):
    """Transposed strided sparse conv: a coarse tensor back onto a given finer coordinate set.

    Output site p receives ``W[a]^T``-weighted input at every coarse site q with ``p = s * q + d_a``
    (for kernel 2, stride 2: exactly the parent ``q = floor(p / 2)``). Its map is the strided conv's map
    reversed, so it is shared with the matching downsampling conv.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        dilation: int = 1,
        bias: bool = False,
    ) -> None:
        if stride < 2:
            raise ValueError(f"a transposed sparse conv needs stride >= 2, got {stride}")
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias)

    def dense_weight(self) -> Tensor:
        """The equivalent ``F.conv_transpose3d`` weight [in, out, k, k, k]."""
        k = self.kernel_size
        return self.weight.reshape(k, k, k, self.in_channels, self.out_channels).permute(3, 4, 0, 1, 2)

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        """x: coarse [N_c, C_in] at stride t; target: finer tensor at stride t / s whose sites are output."""
        self._check_input(x)
        if x.manager is not target.manager:
            raise ValueError("transposed conv: x and target must come from the same coordinate manager")
        if target.stride * self.stride != x.stride:
            raise ValueError(
                f"transposed conv with stride {self.stride} maps tensor stride {x.stride} to "
                f"{x.stride // self.stride}, but the target has stride {target.stride}"
            )
        manager = x.manager
        kmap = manager.kernel_map(target.coord_key, x.coord_key, self.kernel_size, self.stride, self.dilation)
        feats = self._finish(sparse_conv(x.feats, self.weight, kmap.transposed()))
        return target.replace_feats(feats)
