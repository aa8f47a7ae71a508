"""False colour: a one-channel map through a matplotlib colormap to an RGB image, on the model's device.

The colormap is sampled once into a lookup table (``levels`` entries, a buffer that moves with the
module); values in [0, 1] are quantised to the nearest entry, as an 8-bit false-colour image is. Pixels
marked invalid (no LiDAR return) are black, a colour no entry of ``jet`` has, so "nothing there" is not
read as "very near".
"""

from __future__ import annotations

import matplotlib
import torch
from torch import Tensor, nn


def colormap_table(name: str = "jet", levels: int = 256) -> Tensor:
    """matplotlib's colormap ``name`` sampled at ``levels`` evenly spaced values of [0, 1] -> float32
    [levels, 3] RGB in [0, 1]; a ValueError names the colormaps when ``name`` is not one."""
    if levels < 2:
        raise ValueError(f"a colormap table needs at least 2 levels, got {levels}")
    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        raise ValueError(f"unknown matplotlib colormap {name!r} (e.g. jet, turbo, viridis, hsv)") from None
    return torch.as_tensor(cmap(torch.linspace(0, 1, levels).numpy())[:, :3], dtype=torch.float32)


class FalseColour(nn.Module):
    """values [B, H, W] in [0, 1] (clipped), valid [B, H, W] bool -> RGB [B, 3, H, W] in [0, 1].

    Args:
        name: a matplotlib colormap (default ``jet``).
        levels: entries of the lookup table.
    """

    def __init__(self, name: str = "jet", levels: int = 256) -> None:
        super().__init__()
        self.name = name
        self.register_buffer("table", colormap_table(name, levels), persistent=False)

    def forward(self, values: Tensor, valid: Tensor) -> Tensor:
        if values.ndim != 3 or valid.shape != values.shape:
            raise ValueError(f"values and valid must both be [B, H, W], got {tuple(values.shape)} and "
                             f"{tuple(valid.shape)}")
        index = (values.clamp(0.0, 1.0) * (len(self.table) - 1)).round().long()
        rgb = self.table[index] * valid.unsqueeze(-1).to(self.table.dtype)  # [B, H, W, 3]
        return rgb.permute(0, 3, 1, 2).contiguous()

    def extra_repr(self) -> str:
        return f"name={self.name!r}, levels={len(self.table)}"
