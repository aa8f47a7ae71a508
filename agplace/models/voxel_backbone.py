"""MinkFPN-style voxel backbone (MinkLoc++'s 3D branch, as AGPlace uses it) on agplace.sparse.

conv0 (kernel 5, stride 1) -> BN -> ReLU, then per level: a kernel-2 stride-2 conv -> BN -> ReLU ->
``layers[i]`` ECA basic blocks. The level outputs (tensor strides 2, 4, 8, ...; widths ``planes``) feed the
fusion manifold. An optional MinkLoc++ top-down path (1x1 lateral convs and kernel-2 transposed convs)
refines the final map. The global vector is GeM over the final map's voxels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from torch import Tensor, nn

from agplace.sparse import (
    BasicBlock,
    ECABasicBlock,
    GeM,
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
)
from agplace.sparse.voxelize import feature_width


@dataclass
class VoxelBackboneOutput:
    """What :class:`VoxelBackbone` returns.

    Attributes:
        levels: per-level maps, finest to coarsest, widths ``level_channels``.
        final: the last level map, or the top-down output when ``top_down``; width ``out_channels``.
        global_desc: GeM of ``final`` per batch item, [B, out_channels]; zeros for an item with no voxels.
    """

    levels: list[SparseTensor]
    final: SparseTensor
    global_desc: Tensor


class VoxelBackbone(nn.Module):
    """MinkFPN-style sparse voxel backbone.

    Args:
        in_channels: voxel feature width (1 for ``ones`` features).
        planes: width of each level (AGPlace: 64, 128, 256).
        layers: residual blocks per level (AGPlace: 1, 1, 1).
        conv0_kernel_size: kernel of the first, submanifold conv (5).
        block: residual block class, ``ECABasicBlock`` (MinkLoc++) or ``BasicBlock``.
        top_down: add MinkLoc++'s top-down path (AGPlace: no).
        top_down_levels: how many levels the top-down path climbs back (MinkLoc++: 1).
        lateral_dim: width of the top-down path (default ``planes[-1]``).
        gem_p: initial GeM exponent (learnable).
        bn_momentum: BatchNorm momentum.

    Attributes:
        level_channels: widths of ``levels`` in the output.
        out_channels: width of ``final`` and of the global descriptor.
    """

    def __init__(
        self,
        in_channels: int = 1,
        planes: Sequence[int] = (64, 128, 256),
        layers: Sequence[int] = (1, 1, 1),
        conv0_kernel_size: int = 5,
        block: type[BasicBlock] = ECABasicBlock,
        top_down: bool = False,
        top_down_levels: int = 1,
        lateral_dim: int | None = None,
        gem_p: float = 3.0,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__()
        planes, layers = tuple(int(p) for p in planes), tuple(int(n) for n in layers)
        if not planes or len(planes) != len(layers):
            raise ValueError(f"planes {planes} and layers {layers} must be non-empty and of equal length")
        if top_down and not 1 <= top_down_levels < len(planes):
            raise ValueError(f"top_down_levels must be in [1, {len(planes) - 1}], got {top_down_levels}")
        self.in_channels = in_channels
        self.level_channels = planes
        self.top_down = top_down
        self.top_down_levels = top_down_levels if top_down else 0
        self.conv0 = SparseConv3d(in_channels, planes[0], conv0_kernel_size)
        self.bn0 = SparseBatchNorm(planes[0], momentum=bn_momentum)
        self.relu = nn.ReLU()
        self.down = nn.ModuleList()
        self.down_bn = nn.ModuleList()
        self.blocks = nn.ModuleList()
        width = planes[0]
        for p, n in zip(planes, layers):
            self.down.append(SparseConv3d(width, p, kernel_size=2, stride=2))
            self.down_bn.append(SparseBatchNorm(p, momentum=bn_momentum))
            self.blocks.append(nn.Sequential(*[block(p, p, bn_momentum=bn_momentum) for _ in range(n)]))
            width = p
        self.lateral = nn.ModuleList()
        self.up = nn.ModuleList()
        if top_down:
            lateral_dim = int(lateral_dim or planes[-1])
            self.lateral.append(SparseConv3d(planes[-1], lateral_dim, 1))
            for i in range(top_down_levels):
                self.up.append(SparseConvTranspose3d(lateral_dim, lateral_dim, kernel_size=2, stride=2))
                self.lateral.append(SparseConv3d(planes[-2 - i], lateral_dim, 1))
            self.out_channels = lateral_dim
        else:
            self.out_channels = planes[-1]
        self.pool = GeM(p=gem_p)

    def _relu(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feats(self.relu(x.feats))

    def check_input_width(self, features: Sequence[str], key: str) -> None:
        """Refuse the module's voxel ``features`` (``model.voxel_features``) at construction when their width
        is not ``in_channels``, naming this backbone's config ``key`` (``model.ground.init_args.voxel_backbone``)."""
        width = feature_width(features)
        if width != self.in_channels:
            raise ValueError(f"model.voxel_features {list(features)} give {width} channels but the voxel "
                             f"backbone's in_channels is {self.in_channels}: set {key}.init_args.in_channels to "
                             f"{width} (or change model.voxel_features)")

    def forward(self, x: SparseTensor) -> VoxelBackboneOutput:
        """x: voxelised batch, feats [N, in_channels] at tensor stride 1."""
        if x.num_channels != self.in_channels:
            raise ValueError(f"VoxelBackbone expects {self.in_channels} input channels, got {x.num_channels}")
        x = self._relu(self.bn0(self.conv0(x)))
        levels = []
        for down, bn, blocks in zip(self.down, self.down_bn, self.blocks):
            x = blocks(self._relu(bn(down(x))))
            levels.append(x)
        final = levels[-1]
        if self.top_down:
            final = self.lateral[0](final)
            for i, up in enumerate(self.up):
                skip = levels[-2 - i]
                final = up(final, skip) + self.lateral[i + 1](skip)
        return VoxelBackboneOutput(levels=levels, final=final, global_desc=self.pool(final))
