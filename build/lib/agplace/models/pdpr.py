"""PDPR-style late fusion of the camera image and a false-colour depth panorama made from the LiDAR.

Following "PDPR: Panoramic-depth place recognition through the fusion of visual and geometric-aware
features" (Alfaro, Cabrera, Gil, Reinoso, Payá): the RGB image and a depth map of the scene are encoded
by two instances of the same place-recognition network, each giving its own global descriptor, and the
two descriptors are concatenated (the late fusion the paper selects: concatenation beat the sum, the
weighted sum, PCA and learned perceptrons, and late fusion beat early fusion). The depth map is turned
into a 3-channel image by a colour map before its encoder (the preprocessing that gave the paper's best
depth-only recall), and in the orientation high = far (its inverted map).

What differs: PDPR estimates depth from the panorama with a monocular network (Depth Anything v2); here
the depth panorama is the LiDAR's own range image (:class:`~agplace.models.range_image.RangeProjection`,
range / ``max_range``), so the paper's histogram equalisation and sharpening, which adapt relative
estimated depth to a frozen RGB encoder, are left out (metric range needs neither, and both encoders are
trained). The colour map is ``jet`` by default (the paper's example, HSV, is cyclic: the nearest and the
farthest range would both be red); pixels without a return are black. The two encoders are ResNet-18s
(:class:`~agplace.models.ImageBackbone`, no shared weights; the paper's CosPlace used VGG-16), each GeM +
Linear + L2 normalisation (CosPlace's descriptors are unit vectors), 128 + 128 wide, so the concatenation,
divided by sqrt(2), is a unit descriptor of AGPlace's width, 256. The camera and the LiDAR need not be
pixel-aligned: nothing is fused before the descriptors.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agplace.contract import GroundOutput
from agplace.models.colormap import FalseColour
from agplace.models.image_backbone import IMAGENET_WEIGHTS
from agplace.models.pooling import GeM2d
from agplace.models.range_image import RangeProjection

_IMAGENET = IMAGENET_WEIGHTS.transforms()


class PDPRModel(nn.Module):
    """Image + clouds -> [image descriptor, depth-panorama descriptor] / sqrt(2) (PDPR's concatenation).

    Args:
        image_backbone: ResNet-18 :class:`~agplace.models.ImageBackbone` for the camera image.
        depth_backbone: a second one for the false-colour depth panorama (its own weights).
        height / width / fov_up / fov_down / max_range: the depth panorama
            (:class:`~agplace.models.range_image.RangeProjection`, the range channel).
        colormap: the matplotlib colour map of the panorama (``jet``).
        image_dim / depth_dim: width of each part of the descriptor (GeM, then a Linear where it differs).
        gem_p: initial GeM exponent of both branches (learnable).
        normalize: L2-normalise each part (and so the concatenation, divided by sqrt(2)).

    Attributes:
        out_channels: descriptor width, ``image_dim + depth_dim``.
    """

    inputs = ("images", "points")  # agplace.contract: the camera and the raw clouds, never voxelised

    def __init__(self, image_backbone: nn.Module, depth_backbone: nn.Module, height: int = 32, width: int = 256,
                 fov_up: float = 2.0, fov_down: float = -24.9, max_range: float = 20.0, colormap: str = "jet",
                 image_dim: int = 128, depth_dim: int = 128, gem_p: float = 3.0, normalize: bool = True) -> None:
        super().__init__()
        if image_backbone is depth_backbone:
            raise ValueError("PDPR's two encoders have their own weights: give two backbones, not one twice")
        self.image_backbone = image_backbone
        self.depth_backbone = depth_backbone
        self.projection = RangeProjection(height, width, fov_up, fov_down, max_range, ("range",))
        self.false_colour = FalseColour(colormap)
        self.image_pool = GeM2d(image_backbone.out_channels, image_dim, p=gem_p)
        self.depth_pool = GeM2d(depth_backbone.out_channels, depth_dim, p=gem_p)
        self.register_buffer("mean", torch.tensor(_IMAGENET.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET.std).view(1, 3, 1, 1), persistent=False)
        self.image_dim, self.depth_dim = int(image_dim), int(depth_dim)
        self.out_channels = self.image_dim + self.depth_dim
        self.normalize = normalize

    def depth_panoramas(self, points: list[Tensor]) -> Tensor:
        """B clouds [N_i, >=3] -> the false-colour range panoramas [B, 3, height, width], ImageNet-normalised
        as the camera images are (a pixel without a return is black before normalising)."""
        depth = self.projection(points)[:, 0]  # [B, H, W], range / max_range, 0 = no return
        return (self.false_colour(depth, depth > 0) - self.mean) / self.std

    def embeddings(self, images: Tensor, points: list[Tensor]) -> tuple[Tensor, Tensor]:
        """images [B, 3, H, W], B clouds -> (d_image [B, image_dim], d_depth [B, depth_dim]), each unit norm
        with ``normalize``."""
        if images.ndim != 4 or images.shape[0] != len(points):
            raise ValueError(f"images must be [B, 3, H, W] with B = the number of clouds = {len(points)}, got "
                             f"shape {tuple(images.shape)}")
        d_image = self.image_pool(self.image_backbone(images)[-1])
        d_depth = self.depth_pool(self.depth_backbone(self.depth_panoramas(points))[-1])
        if self.normalize:
            d_image, d_depth = F.normalize(d_image, dim=-1), F.normalize(d_depth, dim=-1)
        return d_image, d_depth

    def forward(self, images: Tensor, points: list[Tensor]) -> GroundOutput:
        """images [B, 3, H, W] (ImageNet-normalised), B clouds [N_i, >=3] -> GroundOutput with descriptor
        [B, image_dim + depth_dim] (unit norm with ``normalize``); no modal embeddings (the parts are
        narrower than the aerial descriptor). An all-zero image (a failed camera) and an empty cloud (a
        failed LiDAR) are valid input."""
        d_image, d_depth = self.embeddings(images, points)
        descriptor = torch.cat([d_image, d_depth], dim=-1)  # normalised: the unit parts over sqrt(2)
        return GroundOutput(F.normalize(descriptor, dim=-1) if self.normalize else descriptor)
