"""MinkLoc++-style late fusion: one descriptor per modality, concatenated (the Table 7 baseline).

Komorowski, Wysoczanska, Trzcinski, "MinkLoc++: Lidar and Monocular Image Fusion for Place Recognition"
(IJCNN 2021): the image and the point cloud are encoded by separate networks, each pooled to its own
global vector; the multi-modal descriptor is their concatenation. No information flows between the
branches before pooling, which is the contrast with AGPlace's fusion manifold.

Here, at AGPlace's widths so that runtime and memory compare like with like: ResNet-18 to layer3
(256 channels) + GeM + Linear to ``image_dim``; the MinkFPN voxel backbone with AGPlace's planes and
MinkLoc3D's top-down path + its GeM + Linear to ``cloud_dim``; descriptor = L2-normalised
``[e_img, e_cloud]``, width ``image_dim + cloud_dim`` (128 + 128 = 256, AGPlace's descriptor width).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agplace.contract import GroundOutput
from agplace.models.image_backbone import ImageBackbone
from agplace.models.pooling import GeM2d, projection
from agplace.models.voxel_backbone import VoxelBackbone
from agplace.sparse import SparseTensor


class LateFusionModel(nn.Module):
    """Image + voxels -> concatenated, L2-normalised descriptor (MinkLoc++ late fusion).

    Args:
        image_backbone: multi-level image encoder with ``out_channels`` (its last map is pooled), e.g.
            :class:`ImageBackbone`.
        voxel_backbone: :class:`VoxelBackbone`; its ``global_desc`` (GeM of ``final``) is the cloud vector.
        image_dim: width of the image part of the descriptor (a Linear projects where it differs).
        cloud_dim: width of the cloud part of the descriptor (likewise).
        normalize: L2-normalise the concatenated descriptor.
        gem_p: initial exponent of the image GeM (learnable).

    Attributes:
        out_channels: descriptor width, ``image_dim + cloud_dim``.

    Its :class:`~agplace.contract.GroundOutput` has the descriptor only: the two parts are narrower than the
    aerial descriptor, so the MVMM's modal terms have nothing to compare (train it with a loss that reads
    the descriptor, e.g. configs/model/loss_triplet.yaml).
    """

    inputs = ("images", "voxels")  # agplace.contract: what the module feeds it

    def __init__(
        self,
        image_backbone: nn.Module,
        voxel_backbone: VoxelBackbone,
        image_dim: int = 128,
        cloud_dim: int = 128,
        normalize: bool = True,
        gem_p: float = 3.0,
    ) -> None:
        super().__init__()
        self.image_backbone = image_backbone
        self.voxel_backbone = voxel_backbone
        self.image_pool = GeM2d(image_backbone.out_channels, image_dim, p=gem_p)
        self.cloud_proj = projection(voxel_backbone.out_channels, cloud_dim)
        self.image_dim, self.cloud_dim = int(image_dim), int(cloud_dim)
        self.normalize = normalize
        self.out_channels = self.image_dim + self.cloud_dim

    def branch_parameters(self) -> dict[str, list[nn.Parameter]]:
        """``{"voxel": the voxel backbone's parameters}``, trained at ``lr_voxel`` (agplace.contract)."""
        return {"voxel": list(self.voxel_backbone.parameters())}

    def check_voxel_input(self, voxel_size: float, features: Sequence[str]) -> None:
        """The voxel backbone's input width against the module's voxel ``features`` (agplace.contract)."""
        self.voxel_backbone.check_input_width(features, "model.ground.init_args.voxel_backbone")

    def embeddings(self, images: Tensor, voxels: SparseTensor) -> tuple[Tensor, Tensor]:
        """images [B, 3, H, W], voxels (batch size B) -> (e_img [B, image_dim], e_cloud [B, cloud_dim]).

        An item without voxels (a dropped LiDAR) pools to a zero cloud vector before the projection.
        """
        if images.ndim != 4 or images.shape[0] != voxels.batch_size:
            raise ValueError(
                f"images must be [B, 3, H, W] with B = voxels.batch_size = {voxels.batch_size}, "
                f"got shape {tuple(images.shape)}"
            )
        e_img = self.image_pool(self.image_backbone(images)[-1])
        e_cloud = self.cloud_proj(self.voxel_backbone(voxels).global_desc)
        return e_img, e_cloud

    def forward(self, images: Tensor, voxels: SparseTensor) -> GroundOutput:
        """images [B, 3, H, W] (ImageNet-normalised), voxels: SparseTensor with batch size B
        -> GroundOutput with descriptor [B, image_dim + cloud_dim] (unit norm with ``normalize``).

        All-zero images (a dropped camera) and items without voxels (a dropped LiDAR) are valid input.
        """
        descriptor = torch.cat(self.embeddings(images, voxels), dim=-1)
        return GroundOutput(F.normalize(descriptor, dim=-1) if self.normalize else descriptor)


def build_late_fusion_model(
    image_weights: str | Path | None = None,
    voxel_in_channels: int = 1,
    image_dim: int = 128,
    cloud_dim: int = 128,
) -> LateFusionModel:
    """The late-fusion baseline at AGPlace's widths: ResNet-18 to layer3, voxel planes 64/128/256 with
    MinkLoc3D's top-down path (one level, 256 wide), descriptor 128 + 128 = 256."""
    image = ImageBackbone(image_weights, layers=3)
    voxel = VoxelBackbone(in_channels=voxel_in_channels, top_down=True, top_down_levels=1)
    return LateFusionModel(image, voxel, image_dim, cloud_dim)
