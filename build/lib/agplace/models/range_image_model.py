"""LiDAR place recognition with a 2-D image-retrieval network on the scan's range image.

Following the study "Evaluation of Long-term LiDAR Place Recognition": the LiDAR scan is exported as a 360-degree range (depth) or intensity image and
described by an image-retrieval network, CNNRetr (Radenovic et al.): a fully convolutional backbone, GeM
pooling, L2 normalisation (the paper finds it on a par with NetVLAD, and the range image more robust to
long-term change than the intensity image). Here: the range image of
:class:`~agplace.models.range_image.RangeProjection` (the channels the config names, by default range and
intensity) -> ResNet-18 (:class:`~agplace.models.ImageBackbone`, its first convolution adapted to the
channel count: :func:`adapt_input_channels`) -> GeM -> Linear (in the place of CNNRetr's whitening, which
is fitted after training on matching pairs; here it is trained with the loss) -> L2-normalised descriptor
[B, 256]. The paper feeds 8-bit grey images to a network made for RGB; with one channel the adapted
convolution computes exactly that. A single-modal model: it has no modal embeddings for the MVMM terms.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agplace.contract import GroundOutput
from agplace.models.image_backbone import IMAGENET_WEIGHTS
from agplace.models.pooling import GeM2d
from agplace.models.range_image import RangeProjection

_IMAGENET = IMAGENET_WEIGHTS.transforms()
GREY_MEAN = sum(_IMAGENET.mean) / 3
GREY_STD = sum(_IMAGENET.std) / 3
"""ImageNet's statistics for a grey image (the means of the RGB ones): a range image in [0, 1] is
normalised with them, as an RGB image is with the RGB ones."""


def adapt_input_channels(backbone: nn.Module, channels: int) -> nn.Module:
    """Replace ``backbone.conv1`` (a 3-channel ``nn.Conv2d``) by one of ``channels`` inputs whose kernel for
    every channel is the sum of the RGB kernels divided by ``channels``: an image whose channels all equal
    a grey image g gives the response the RGB convolution gives to g replicated three times (with ImageNet
    weights: what the pretrained network saw of a grey picture). Returns the backbone (changed in place);
    3 channels leave it as it is."""
    conv = backbone.conv1
    if not isinstance(conv, nn.Conv2d) or conv.in_channels != 3:
        raise TypeError(f"adapt_input_channels expects conv1 to be a 3-channel Conv2d, got {conv}")
    if channels < 1:
        raise ValueError(f"channels must be >= 1, got {channels}")
    if channels == 3:
        return backbone
    new = nn.Conv2d(channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation,
                    conv.groups, conv.bias is not None, conv.padding_mode)
    with torch.no_grad():
        new.weight.copy_(conv.weight.sum(dim=1, keepdim=True).expand_as(new.weight) / channels)
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    backbone.conv1 = new.to(conv.weight.device, conv.weight.dtype)
    return backbone


class RangeImageModel(nn.Module):
    """Clouds -> range image -> ResNet-18 -> GeM -> L2-normalised descriptor (LiDAR only).

    Args:
        backbone: a ResNet-18 :class:`~agplace.models.ImageBackbone` (its last map is pooled); its first
            convolution is adapted to ``len(channels)`` inputs (:func:`adapt_input_channels`).
        height / width / fov_up / fov_down / max_range / channels: the range image
            (:class:`~agplace.models.range_image.RangeProjection`; defaults for the synthtown demo).
        out_dim: descriptor width (a Linear after GeM where it differs from the backbone's).
        gem_p: initial GeM exponent (learnable).
        normalize: L2-normalise the descriptor.

    Attributes:
        projection: the :class:`RangeProjection`; out_channels: the descriptor width.
    """

    inputs = ("points",)  # agplace.contract: the raw clouds, never voxelised

    def __init__(self, backbone: nn.Module, height: int = 32, width: int = 256, fov_up: float = 2.0,
                 fov_down: float = -24.9, max_range: float = 20.0,
                 channels: tuple[str, ...] = ("range", "intensity"), out_dim: int = 256, gem_p: float = 3.0,
                 normalize: bool = True) -> None:
        super().__init__()
        self.projection = RangeProjection(height, width, fov_up, fov_down, max_range, tuple(channels))
        self.backbone = adapt_input_channels(backbone, len(self.projection.channels))
        self.pool = GeM2d(backbone.out_channels, out_dim, p=gem_p)
        self.out_channels = int(out_dim)
        self.normalize = normalize

    def range_images(self, points: list[Tensor]) -> Tensor:
        """B clouds [N_i, >=3] -> the backbone's input [B, C, height, width]: the projection, ImageNet's
        grey statistics applied (:data:`GREY_MEAN`, :data:`GREY_STD`)."""
        return (self.projection(points) - GREY_MEAN) / GREY_STD

    def forward(self, points: list[Tensor]) -> GroundOutput:
        """B clouds [N_i, >=3] (an empty cloud is a failed LiDAR) -> GroundOutput, descriptor [B, out_dim]
        (unit norm with ``normalize``); no modal embeddings."""
        descriptor = self.pool(self.backbone(self.range_images(points))[-1])
        return GroundOutput(F.normalize(descriptor, dim=-1) if self.normalize else descriptor)
