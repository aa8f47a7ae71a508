"""Model components: backbones, fusion, aggregators (see docs/architecture.md section 3)."""

from agplace.models.aerial import AerialEncoder, AerialModel
from agplace.models.aggregators import GeMLinear, MixVPR, NetVLAD
from agplace.models.fusion import (
    AttentionUpdate,
    FusionManifold,
    MLPUpdate,
    ODEUpdate,
    ReLULinearField,
    StateUpdate,
)
from agplace.models.ground import GroundModel, GroundOutput, build_ground_model, drop_image, drop_lidar
from agplace.models.image_backbone import (
    ImageBackbone,
    PretrainedWeightsUnavailable,
    defer_pretrained_weights,
)
from agplace.models.pooling import GeM2d
from agplace.models.single_modal import ImageOnlyModel, LidarOnlyModel
from agplace.models.stage2 import Stage2
from agplace.models.voxel_backbone import VoxelBackbone, VoxelBackboneOutput

__all__ = [
    "AerialEncoder",
    "AerialModel",
    "AttentionUpdate",
    "FusionManifold",
    "GeM2d",
    "GeMLinear",
    "GroundModel",
    "GroundOutput",
    "ImageBackbone",
    "ImageOnlyModel",
    # re-exported from the modules imported below (they import this package's names themselves)
    "LateFusionModel",
    "LidarOnlyModel",
    "MLPUpdate",
    "MixVPR",
    "NetVLAD",
    "ODEUpdate",
    "PDPRModel",
    "PretrainedWeightsUnavailable",
    "RangeImageModel",
    "RangeProjection",
    "ReLULinearField",
    "Stage2",
    "StateUpdate",
    "VoxelBackbone",
    "VoxelBackboneOutput",
    "build_ground_model",
    "build_late_fusion_model",
    "defer_pretrained_weights",
    "drop_image",
    "drop_lidar",
]
from agplace.models.late_fusion import LateFusionModel, build_late_fusion_model
from agplace.models.pdpr import PDPRModel
from agplace.models.range_image import RangeProjection
from agplace.models.range_image_model import RangeImageModel
