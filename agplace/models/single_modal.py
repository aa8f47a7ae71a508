"""Single-modality ground models (baselines): the camera alone, or the LiDAR alone.

- :class:`ImageOnlyModel`: an image backbone (ResNet-18 to layer3, as AGPlace's image branch) and one
  global aggregator (:mod:`agplace.models.aggregators`: GeM, NetVLAD, MixVPR), L2-normalised. It declares
  ``inputs = ("images",)``, so its batches are never voxelised.
- :class:`LidarOnlyModel`: MinkLoc3Dv2-style (Komorowski, "Improving Point Cloud Based Place Recognition
  with Ranking-based Loss and Large Batch Training", ICPR 2022): the sparse voxel backbone with its GeM
  global vector, a linear projection, L2-normalised; ``inputs = ("voxels",)``. MinkLoc3Dv2's own loss
  (truncated smooth-AP) and large batches are not reproduced: it trains under the config's loss.

Both return a :class:`~agplace.contract.GroundOutput` with the descriptor only (no modal embeddings), so
the MVMM's modal terms are left out: train them with a loss that reads the descriptor.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from agplace.contract import GroundOutput
from agplace.models.voxel_backbone import VoxelBackbone
from agplace.sparse import SparseTensor


class ImageOnlyModel(nn.Module):
    """images -> aggregator(last image map) -> L2-normalised descriptor.

    Args:
        image_backbone: multi-level image encoder with ``out_channels`` whose last map is aggregated, e.g.
            :class:`agplace.models.ImageBackbone` (layers 3: 256 channels at stride 16).
        aggregator: maps [B, image_backbone.out_channels, h, w] to [B, out_channels]; its ``in_channels``
            must equal the backbone's ``out_channels``.
        normalize: L2-normalise the descriptor.

    Attributes:
        out_channels: descriptor width, the aggregator's.
    """

    inputs = ("images",)  # agplace.contract: the clouds are never voxelised for it

    def __init__(self, image_backbone: nn.Module, aggregator: nn.Module, normalize: bool = True) -> None:
        super().__init__()
        width = int(image_backbone.out_channels)
        theirs = getattr(aggregator, "in_channels", None)
        if theirs is not None and int(theirs) != width:
            raise ValueError(f"the aggregator {type(aggregator).__name__} takes {theirs} channels but the image "
                             f"backbone gives {width}: set the aggregator's init_args.in_channels to {width}")
        if not hasattr(aggregator, "out_channels"):
            raise TypeError(f"the aggregator {type(aggregator).__name__} must say its width (out_channels)")
        self.image_backbone = image_backbone
        self.aggregator = aggregator
        self.normalize = normalize
        self.out_channels = int(aggregator.out_channels)

    def forward(self, images: Tensor) -> GroundOutput:
        """images [B, 3, H, W] (ImageNet-normalised) -> GroundOutput with descriptor [B, out_channels] (unit
        norm with ``normalize``). All-zero images (a failed camera) are valid input."""
        descriptor = self.aggregator(self.image_backbone(images)[-1])
        return GroundOutput(F.normalize(descriptor, dim=-1) if self.normalize else descriptor)


class LidarOnlyModel(nn.Module):
    """voxels -> VoxelBackbone's GeM vector -> Linear -> L2-normalised descriptor.

    Args:
        voxel_backbone: :class:`VoxelBackbone`; its ``global_desc`` (GeM over the final map) is projected.
        out_channels: descriptor width (256, the aerial descriptors').
        normalize: L2-normalise the descriptor.

    The projection is a Linear whatever the widths (GeM of the final map is non-negative; the layer lets the
    descriptor use the whole sphere). An item without voxels (a failed LiDAR) pools to zeros, so its
    descriptor is the normalised bias of the projection: the same for every empty cloud, finite, unit norm.
    """

    inputs = ("voxels",)  # agplace.contract: the images are not read

    def __init__(self, voxel_backbone: VoxelBackbone, out_channels: int = 256, normalize: bool = True) -> None:
        super().__init__()
        if out_channels < 1:
            raise ValueError(f"out_channels must be >= 1, got {out_channels}")
        self.voxel_backbone = voxel_backbone
        self.proj = nn.Linear(voxel_backbone.out_channels, int(out_channels))
        self.normalize = normalize
        self.out_channels = int(out_channels)

    def branch_parameters(self) -> dict[str, list[nn.Parameter]]:
        """Every parameter in the ``"voxel"`` group: the projection is part of the LiDAR network, trained at
        ``lr_voxel`` with it (agplace.contract)."""
        return {"voxel": list(self.parameters())}

    def check_voxel_input(self, voxel_size: float, features: Sequence[str]) -> None:
        """The voxel backbone's input width against the module's voxel ``features`` (agplace.contract)."""
        self.voxel_backbone.check_input_width(features, "model.ground.init_args.voxel_backbone")

    def forward(self, voxels: SparseTensor) -> GroundOutput:
        """voxels: SparseTensor of batch size B (feats [N, in_channels]) -> GroundOutput with descriptor
        [B, out_channels] (unit norm with ``normalize``). Items without voxels are valid input."""
        descriptor = self.proj(self.voxel_backbone(voxels).global_desc)
        return GroundOutput(F.normalize(descriptor, dim=-1) if self.normalize else descriptor)
