"""Global pooling of dense 2D feature maps (the image-side aggregators) and the width-matching helper.

GeM on sparse voxel maps lives in :mod:`agplace.sparse` (``GeM``); this is its dense counterpart.
Aggregators follow OpenVPRLab's contract: built with the backbone's ``in_channels``, they expose
``out_channels`` so the next component can be sized from it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from agplace.precision import at_least_float32


def projection(in_features: int, out_features: int) -> nn.Module:
    """``nn.Linear(in, out)`` where the widths differ, ``nn.Identity`` where they already agree.

    This is the chart rule of the official implementation (a Linear to C, identity where the width is C)
    and the "projected to 256 if needed" rule of the per-modal embeddings.
    """
    if in_features < 1 or out_features < 1:
        raise ValueError(f"widths must be >= 1, got {in_features} -> {out_features}")
    return nn.Identity() if in_features == out_features else nn.Linear(in_features, out_features)


def gem2d(x: Tensor, p: Tensor | float, eps: float = 1e-6) -> Tensor:
    """Generalised mean over the spatial positions, ``(mean_hw clamp(x, eps)^p)^(1/p)``.

    Args:
        x: float [B, C, H, W].
        p: exponent (scalar tensor or float); 1 is average pooling, large p tends to max pooling.
        eps: lower clamp that keeps the power and its gradient finite on ReLU zeros.

    Returns:
        [B, C], in ``x``'s dtype; computed in float32 at least, so ``x^3`` cannot overflow half precision.
    """
    work = at_least_float32(x)
    pooled = work.clamp(min=eps).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)
    return pooled.to(x.dtype)


def grid_gem2d(x: Tensor, p: Tensor | float, grid: int, eps: float = 1e-6) -> Tensor:
    """GeM over each cell of a ``grid`` x ``grid`` partition of the map, [B, C * grid^2].

    The output is the [B, C, grid, grid] map flattened (rows top to bottom, as the image); ``grid=1``
    is :func:`gem2d`. Computed in float32 at least, as :func:`gem2d`.
    """
    work = at_least_float32(x)
    pooled = nn.functional.adaptive_avg_pool2d(work.clamp(min=eps).pow(p), grid).pow(1.0 / p)
    return pooled.flatten(1).to(x.dtype)


class GeM2d(nn.Module):
    """GeM pooling of a 2D map with a learnable exponent, optionally projected to ``out_channels``.

    Args:
        in_channels: width C of the incoming map (the backbone's ``out_channels``).
        out_channels: descriptor width; a Linear projects to it when it differs from ``in_channels``
            (default: no projection).
        p: initial exponent (3, as in the official code).
        eps: clamp of the activations before the power.
        learn_p: train ``p`` (True) or keep it fixed.

    Attributes:
        out_channels: width of the output vector.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int | None = None,
        p: float = 3.0,
        eps: float = 1e-6,
        learn_p: bool = True,
    ) -> None:
        super().__init__()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels) if out_channels is not None else self.in_channels
        self.p = nn.Parameter(torch.tensor(float(p)), requires_grad=learn_p)
        self.eps = eps
        self.proj = projection(self.in_channels, self.out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """x: [B, in_channels, H, W] -> [B, out_channels]."""
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"GeM2d expects x of shape [B, {self.in_channels}, H, W], got {tuple(x.shape)}"
            )
        return self.proj(gem2d(x, self.p, self.eps))

    def extra_repr(self) -> str:
        return (
            f"in_channels={self.in_channels}, out_channels={self.out_channels}, "
            f"p={float(self.p.detach()):.3f}, eps={self.eps}"
        )
