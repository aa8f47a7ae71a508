"""Residual blocks on SparseTensors: the ECA channel attention, BasicBlock and ECABasicBlock (MinkLoc++)."""

from __future__ import annotations

import math

import torch
from torch import nn

from agplace.sparse.conv import SparseConv3d
from agplace.sparse.nn import SparseBatchNorm, broadcast_mul, global_avg_pool
from agplace.sparse.tensor import SparseTensor


def eca_kernel_size(channels: int, gamma: int = 2, b: int = 1) -> int:
    """ECA-Net's adaptive 1D kernel size: ``t = int(|(log2 C + b) / gamma|)``, rounded up to odd.

    64 channels -> 3, 128 and 256 -> 5.
    """
    t = int(abs((math.log2(channels) + b) / gamma))
    return t if t % 2 else t + 1


class ECALayer(nn.Module):
    """Efficient channel attention: per-item average -> 1D conv across channels -> sigmoid -> scale.

    Args:
        channels: feature width C (sets the 1D kernel size, see :func:`eca_kernel_size`).
    """

    def __init__(self, channels: int, gamma: int = 2, b: int = 1) -> None:
        super().__init__()
        k = eca_kernel_size(channels, gamma, b)
        self.conv = nn.Conv1d(1, 1, kernel_size=k, padding=(k - 1) // 2, bias=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = global_avg_pool(x)  # [B, C]
        y = torch.sigmoid(self.conv(y[:, None, :])[:, 0, :])
        return broadcast_mul(x, y)


class BasicBlock(nn.Module):
    """ResNet basic block: conv3-BN-ReLU-conv3-BN, plus the (projected) input, ReLU.

    Args:
        in_channels, out_channels: widths; a 1x1 (strided) conv + BN projects the shortcut when they
            differ or ``stride > 1``.
        stride: stride of the first conv (1 keeps the coordinates).
        dilation: dilation of both 3x3x3 convs.
        bn_momentum: BatchNorm momentum.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        dilation: int = 1,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(in_channels, out_channels, 3, stride=stride, dilation=dilation)
        self.norm1 = SparseBatchNorm(out_channels, momentum=bn_momentum)
        self.conv2 = SparseConv3d(out_channels, out_channels, 3, stride=1, dilation=dilation)
        self.norm2 = SparseBatchNorm(out_channels, momentum=bn_momentum)
        self.relu = nn.ReLU()
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                SparseConv3d(in_channels, out_channels, 1, stride=stride),
                SparseBatchNorm(out_channels, momentum=bn_momentum),
            )

    def _attend(self, x: SparseTensor) -> SparseTensor:
        return x

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.norm1(self.conv1(x))
        out = out.replace_feats(self.relu(out.feats))
        out = self._attend(self.norm2(self.conv2(out)))
        residual = self.downsample(x) if self.downsample is not None else x
        return out.replace_feats(self.relu(out.feats + residual.feats))


class ECABasicBlock(BasicBlock):
    """BasicBlock with ECA on the second BN's output, before the residual add (MinkLoc++'s ECABasicBlock)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        dilation: int = 1,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__(in_channels, out_channels, stride, dilation, bn_momentum)
        self.eca = ECALayer(out_channels)

    def _attend(self, x: SparseTensor) -> SparseTensor:
        return self.eca(x)
