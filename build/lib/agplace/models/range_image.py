"""Spherical projection of LiDAR clouds into range images: the panorama a spinning LiDAR sees.

A point (x, y, z) at range r = |(x, y, z)| has azimuth a = atan2(y, x) and elevation e = asin(z / r).
Rows split the vertical field of view [fov_down, fov_up] (degrees) into ``height`` equal bins, row 0 the
highest (points above or below it are clamped into the first or last row, so no return is lost); columns
split the full turn into ``width`` bins, column ``floor((1 - a / pi) / 2 * width) mod width``: the
direction a = 0 (+x) is at the centre column and azimuth decreases to the right, as a panorama looking
outward (with the demo's north-up clouds +x is east). Where several points fall in one pixel the nearest
wins (the lowest point index among equal ranges).

Channels, by name (:data:`RANGE_CHANNELS`): ``range``, r / ``max_range`` clipped to 1; ``intensity``, the
cloud's 4th column as stored (KITTI-360 and synthtown: reflectance in [0, 1]), zero for clouds of 3
columns so that the width of the image is the config's, whatever the layout. A pixel without a return is
0 in every channel (an empty cloud, a failed LiDAR, gives an all-zero image). Non-finite points and points
at the origin are dropped. No gradient flows through the projection; it runs on the clouds' device.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from agplace.precision import autocast_off

RANGE_CHANNELS = ("range", "intensity")
"""What a range-image pixel may hold, by name."""


@dataclass(frozen=True)
class RangeProjection:
    """Clouds -> range images [B, C, height, width] (see the module docstring for the conventions).

    Defaults fit the synthtown demo: its LiDAR is an HDL-64E-like +2 to -24.9 degrees (32 beams in the
    tiny preset, 64 in demo: one or two beams a row), and the demo crops clouds to the 25 m tile, so no
    range exceeds ~18 m (``max_range`` 20 m). 256 columns are 1.4 degrees each.

    Attributes:
        height / width: rows (elevation bins) and columns (azimuth bins).
        fov_up / fov_down: the vertical field of view, degrees (fov_up > fov_down).
        max_range: metres at which the range channel reaches 1 (farther points are kept, clipped to 1).
        channels: names out of :data:`RANGE_CHANNELS`, in image order.
    """

    height: int = 32
    width: int = 256
    fov_up: float = 2.0
    fov_down: float = -24.9
    max_range: float = 20.0
    channels: tuple[str, ...] = ("range", "intensity")

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))
        if int(self.height) != self.height or int(self.width) != self.width or self.height < 1 or self.width < 1:
            raise ValueError(f"range image size must be positive integers, got {self.height} x {self.width}")
        if not self.fov_up > self.fov_down:
            raise ValueError(f"fov_up must be above fov_down (degrees), got {self.fov_up} and {self.fov_down}")
        if not self.max_range > 0:
            raise ValueError(f"max_range must be positive, got {self.max_range}")
        bad = [c for c in self.channels if c not in RANGE_CHANNELS]
        if not self.channels or bad or len(set(self.channels)) != len(self.channels):
            raise ValueError(f"channels must be distinct names out of {list(RANGE_CHANNELS)}, got "
                             f"{list(self.channels)}")

    def pixels(self, xyz: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """xyz [N, 3] float -> (row [N] long, column [N] long, range [N]) of every point."""
        r = xyz.norm(dim=1)
        elevation = torch.rad2deg(torch.asin((xyz[:, 2] / r.clamp(min=1e-12)).clamp(-1.0, 1.0)))
        row = torch.floor((self.fov_up - elevation) / (self.fov_up - self.fov_down) * self.height)
        row = row.clamp(0, self.height - 1).long()
        azimuth = torch.atan2(xyz[:, 1], xyz[:, 0])
        col = torch.floor(0.5 * (1.0 - azimuth / math.pi) * self.width).long().remainder(self.width)
        return row, col, r

    @torch.no_grad()
    def __call__(self, points: Sequence[Tensor]) -> Tensor:
        """B clouds [N_i, >=3] (x, y, z[, intensity, ...]) on one device -> float32 [B, C, height, width]."""
        if len(points) == 0:
            raise ValueError("the range projection needs at least one cloud (an empty cloud is fine, no cloud "
                             "is not)")
        device = points[0].device
        for i, p in enumerate(points):
            if p.ndim != 2 or p.shape[1] < 3:
                raise ValueError(f"cloud {i} must be [N, >=3] (x, y, z, ...), got shape {tuple(p.shape)}")
            if p.device != device:
                raise ValueError(f"cloud {i} is on {p.device} but cloud 0 on {device}: one device per batch")
        b, h, w = len(points), int(self.height), int(self.width)
        with autocast_off(device.type):
            xyz = torch.cat([p[:, :3] for p in points]).float()
            intensity = torch.cat([p[:, 3] if p.shape[1] > 3 else p.new_zeros(len(p)) for p in points]).float()
            item = torch.repeat_interleave(torch.arange(b, device=device),
                                           torch.tensor([len(p) for p in points], device=device))
            keep = torch.isfinite(xyz).all(dim=1) & (xyz.norm(dim=1) > 0)
            xyz, intensity, item = xyz[keep], torch.nan_to_num(intensity[keep]), item[keep]
            row, col, r = self.pixels(xyz)
            pixel = (item * h + row) * w + col
            # the nearest range per pixel, then the first point (lowest index) at that range
            nearest = torch.full((b * h * w,), math.inf, device=device).scatter_reduce(0, pixel, r, "amin")
            wins = r == nearest[pixel]
            n = len(r)
            winner = torch.full((b * h * w,), n, dtype=torch.long, device=device).scatter_reduce(
                0, pixel[wins], torch.arange(n, device=device)[wins], "amin")
            hit = winner < n
            values = {"range": (r / self.max_range).clamp(max=1.0), "intensity": intensity}
            image = torch.zeros(b * h * w, len(self.channels), device=device)
            for c, name in enumerate(self.channels):
                image[hit, c] = values[name][winner[hit]]
        return image.view(b, h, w, len(self.channels)).permute(0, 3, 1, 2).contiguous()
