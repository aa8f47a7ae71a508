"""Sparse voxel tensors on plain PyTorch (no MinkowskiEngine, no spconv).

Coordinates are int64 [N, 4] (batch, x, y, z), features float [N, C]; kernel maps come from sorted
collision-checked 64-bit keys and ``torch.searchsorted`` and are cached on a coordinate manager shared
by every tensor derived from one input. See docs/architecture.md section 4.
"""

from agplace.sparse.blocks import BasicBlock, ECABasicBlock, ECALayer, eca_kernel_size
from agplace.sparse.conv import SparseConv3d, SparseConvTranspose3d
from agplace.sparse.conv_ops import sparse_conv
from agplace.sparse.kernel_map import (
    KernelMap,
    downsample_coords,
    kernel_offsets,
    strided_map,
    submanifold_map,
)
from agplace.sparse.keys import CoordIndex, KeyPacker
from agplace.sparse.manager import CoordinateManager
from agplace.sparse.nn import (
    FeatureWise,
    GeM,
    GlobalAvgPool,
    GlobalMaxPool,
    SparseBatchNorm,
    SparseLinear,
    SparseReLU,
    broadcast_add,
    broadcast_mul,
    gem_pool,
    global_avg_pool,
    global_max_pool,
    global_sum_pool,
    grid_avg_pool,
    grid_cells,
)
from agplace.sparse.tensor import SparseTensor
from agplace.sparse.voxelize import VOXEL_FEATURES, voxelize

__all__ = [
    "VOXEL_FEATURES",
    "BasicBlock",
    "CoordIndex",
    "CoordinateManager",
    "ECABasicBlock",
    "ECALayer",
    "FeatureWise",
    "GeM",
    "GlobalAvgPool",
    "GlobalMaxPool",
    "KernelMap",
    "KeyPacker",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseLinear",
    "SparseReLU",
    "SparseTensor",
    "broadcast_add",
    "broadcast_mul",
    "downsample_coords",
    "eca_kernel_size",
    "gem_pool",
    "global_avg_pool",
    "global_max_pool",
    "global_sum_pool",
    "grid_avg_pool",
    "grid_cells",
    "kernel_offsets",
    "sparse_conv",
    "strided_map",
    "submanifold_map",
    "voxelize",
]
