"""Global aggregators of a dense 2D feature map into one vector, for the image-only baselines.

Each takes ``in_channels`` (the backbone's ``out_channels``) and exposes ``out_channels``, like
:class:`agplace.models.GeM2d`; none normalises its output (the ground model does, once):

- :class:`GeMLinear`: GeM pooling, then a learned linear layer (Radenovic, Tolias, Chum, "Fine-tuning CNN
  Image Retrieval with No Human Annotation", TPAMI 2019: GeM with its end-to-end learned whitening).
- :class:`NetVLAD`: soft assignment to learned clusters and summed residuals (Arandjelovic, Gronat, Torii,
  Pajdla, Sivic, "NetVLAD: CNN architecture for weakly supervised place recognition", CVPR 2016), then a
  linear layer to ``out_channels``.
- :class:`MixVPR`: MixVPR's feature mixer (Ali-bey, Chaib-draa, Giguere, "MixVPR: Feature Mixing for Visual
  Place Recognition", WACV 2023): MLP blocks over the flattened spatial positions of each channel, then a
  channel and a row projection.

All three compute in float32 at least (:func:`agplace.precision.at_least_float32`; NetVLAD and MixVPR with
autocast off, their softmax and normalisations being what half precision rounds badly) and return the
input's dtype, as GeM does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agplace.models.pooling import GeM2d
from agplace.precision import at_least_float32, autocast_off


def _check_map(name: str, x: Tensor, channels: int) -> None:
    if x.ndim != 4 or x.shape[1] != channels:
        raise ValueError(f"{name} expects a map of shape [B, {channels}, H, W], got {tuple(x.shape)}")


class GeMLinear(nn.Module):
    """GeM over the map, then ``nn.Linear(in_channels, out_channels)`` (learned whitening), always present.

    Args:
        in_channels: width C of the map.
        out_channels: output width (256: AGPlace's descriptor width).
        p: initial GeM exponent (learnable, 3 as in Radenovic et al.).

    Unlike ``GeM2d(in, out)``, the linear layer is kept when the widths agree: a GeM vector of ReLU maps is
    non-negative, and the layer lets the descriptor use the whole sphere the aerial descriptors live on.
    """

    def __init__(self, in_channels: int, out_channels: int = 256, p: float = 3.0) -> None:
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.gem = GeM2d(self.in_channels, p=p)
        self.whiten = nn.Linear(self.in_channels, self.out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """x [B, in_channels, H, W] -> [B, out_channels]."""
        return self.whiten(self.gem(x))


class NetVLAD(nn.Module):
    """NetVLAD: local features softly assigned to ``clusters`` learned centroids, residuals summed.

    For local features x_i (the map's H x W positions, L2-normalised along the channels with
    ``normalize_input``), assignment logits w_k . x_i + b_k (a 1x1 convolution), a_k(x_i) their softmax over
    k, the VLAD matrix is V[k] = sum_i a_k(x_i) (x_i - c_k) [K, C]; each row is L2-normalised
    (intra-normalisation), the flattened [K * C] vector is L2-normalised, and a Linear maps it to
    ``out_channels``.

    Initialisation (not from data): centroids c_k are random unit vectors, and the assignment is set from
    them as in the paper's decoupled form, w_k = 2 alpha c_k, b_k = -alpha |c_k|^2, so that for unit
    features the softmax is that of -alpha |x_i - c_k|^2; w, b and c are then trained independently. The
    paper initialises the centroids by k-means on training features; that is not done here.

    Args:
        in_channels: width C of the map.
        out_channels: output width after the linear layer (256).
        clusters: K, the number of centroids (16 for the demo's small maps; the paper: 64).
        alpha: sharpness of the initial assignment.
        normalize_input: L2-normalise each local feature first (as the paper does).

    Attributes:
        vlad_channels: width of the VLAD vector before the linear layer, K * C.
    """

    def __init__(self, in_channels: int, out_channels: int = 256, clusters: int = 16, alpha: float = 10.0,
                 normalize_input: bool = True) -> None:
        super().__init__()
        if clusters < 1:
            raise ValueError(f"NetVLAD needs at least one cluster, got clusters={clusters}")
        if not alpha > 0:
            raise ValueError(f"NetVLAD's alpha must be positive, got {alpha}")
        self.in_channels, self.out_channels, self.clusters = int(in_channels), int(out_channels), int(clusters)
        self.normalize_input = normalize_input
        self.vlad_channels = self.clusters * self.in_channels
        centroids = F.normalize(torch.randn(self.clusters, self.in_channels), dim=1)
        self.centroids = nn.Parameter(centroids)
        self.assign = nn.Conv2d(self.in_channels, self.clusters, kernel_size=1, bias=True)
        with torch.no_grad():
            self.assign.weight.copy_((2.0 * alpha * centroids)[:, :, None, None])
            self.assign.bias.copy_(-alpha * centroids.pow(2).sum(1))
        self.proj = nn.Linear(self.vlad_channels, self.out_channels)

    def vlad(self, x: Tensor) -> Tensor:
        """x [B, in_channels, H, W] -> the normalised VLAD vector [B, K * C] (cluster-major), float32 at least."""
        _check_map("NetVLAD", x, self.in_channels)
        work = at_least_float32(x)
        with autocast_off(work.device.type):
            if self.normalize_input:
                work = F.normalize(work, dim=1)
            a = self.assign(work).flatten(2).softmax(dim=1)  # [B, K, N]
            feats = work.flatten(2)  # [B, C, N]
            v = torch.bmm(a, feats.transpose(1, 2)) - a.sum(2, keepdim=True) * self.centroids  # [B, K, C]
            v = F.normalize(v, dim=2)  # intra-normalisation
            return F.normalize(v.flatten(1), dim=1)

    def forward(self, x: Tensor) -> Tensor:
        """x [B, in_channels, H, W] -> [B, out_channels]."""
        v = self.vlad(x)
        with autocast_off(v.device.type):
            return self.proj(v).to(x.dtype)

    def extra_repr(self) -> str:
        return f"in_channels={self.in_channels}, out_channels={self.out_channels}, clusters={self.clusters}"


class _MixerBlock(nn.Module):
    """x + MLP(LayerNorm(x)) over the last dimension (the flattened positions of one channel)."""

    def __init__(self, positions: int, mlp_ratio: float) -> None:
        super().__init__()
        hidden = max(1, int(round(positions * mlp_ratio)))
        self.mix = nn.Sequential(nn.LayerNorm(positions), nn.Linear(positions, hidden), nn.ReLU(),
                                 nn.Linear(hidden, positions))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.mix(x)


class MixVPR(nn.Module):
    """MixVPR's feature mixer: per channel, MLP blocks over the flattened positions; then projections.

    The map is average-pooled to ``spatial_size`` (adaptive pooling: the identity for a map of that size,
    so MixVPR itself there; the mixer's MLPs have a fixed number of positions, and the demo's image size is
    a data setting), flattened to [B, C, N] (N = h * w, row-major), passed through ``mix_depth`` blocks
    x + MLP(LayerNorm(x)) acting on the N positions of each channel, then a Linear over the channels
    (C -> ``out_channels / out_rows``) and one over the positions (N -> ``out_rows``), flattened to
    [B, out_channels]. A map smaller than ``spatial_size`` is repeated by the adaptive pooling.

    Args:
        in_channels: width C of the map.
        out_channels: output width (256), a multiple of ``out_rows``.
        spatial_size: (h, w) the map is pooled to (4 x 4: a 64 px image at ResNet-18 layer3's stride 16).
        mix_depth: number of mixer blocks (4, MixVPR's).
        mlp_ratio: hidden width of each block's MLP, relative to N (1, MixVPR's).
        out_rows: rows of the position projection (4, MixVPR's).
    """

    def __init__(self, in_channels: int, out_channels: int = 256, spatial_size: Sequence[int] = (4, 4),
                 mix_depth: int = 4, mlp_ratio: float = 1.0, out_rows: int = 4) -> None:
        super().__init__()
        size = tuple(int(s) for s in spatial_size)
        if len(size) != 2 or min(size) < 1:
            raise ValueError(f"MixVPR's spatial_size must be two positive sizes (h, w), got {list(spatial_size)}")
        if out_rows < 1 or out_channels % out_rows:
            raise ValueError(f"MixVPR's out_channels ({out_channels}) must be a multiple of out_rows ({out_rows})")
        if mix_depth < 0 or not mlp_ratio > 0:
            raise ValueError(f"MixVPR needs mix_depth >= 0 and mlp_ratio > 0, got {mix_depth} and {mlp_ratio}")
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.spatial_size, self.out_rows = size, int(out_rows)
        positions = size[0] * size[1]
        self.mixer = nn.Sequential(*[_MixerBlock(positions, mlp_ratio) for _ in range(mix_depth)])
        self.channel_proj = nn.Linear(self.in_channels, self.out_channels // self.out_rows)
        self.row_proj = nn.Linear(positions, self.out_rows)
        for m in self.modules():  # MixVPR's initialisation of its linear layers
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        """x [B, in_channels, H, W] -> [B, out_channels]."""
        _check_map("MixVPR", x, self.in_channels)
        work = at_least_float32(x)
        if tuple(work.shape[-2:]) != self.spatial_size:
            work = F.adaptive_avg_pool2d(work, self.spatial_size)
        with autocast_off(work.device.type):
            z = self.mixer(work.flatten(2))  # [B, C, N]
            z = self.channel_proj(z.transpose(1, 2))  # [B, N, C']
            z = self.row_proj(z.transpose(1, 2))  # [B, C', R]
        return z.flatten(1).to(x.dtype)

    def extra_repr(self) -> str:
        return (f"in_channels={self.in_channels}, out_channels={self.out_channels}, "
                f"spatial_size={self.spatial_size}, out_rows={self.out_rows}")
