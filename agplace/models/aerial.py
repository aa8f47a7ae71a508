"""The aerial (database) model: one ResNet-18 + GeM + MLP encoder per map type, L2-normalised.

Map types (e.g. ``satellite``, ``roadmap``) each have their own encoder (no shared weights); when several
are fused, the model returns the re-normalised mean of their unit descriptors (the paper's Table 6).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agplace.models.image_backbone import ImageBackbone
from agplace.models.pooling import GeM2d, grid_gem2d


def _mean_fusion(per_type: list[Tensor]) -> Tensor:
    """The L2-normalised mean of per-map-type unit descriptors, each [B, D] -> [B, D]."""
    return F.normalize(torch.stack(per_type).mean(dim=0), dim=-1)


FUSIONS = {"mean": _mean_fusion}
"""How several map types' descriptors combine, by ``AerialModel(fuse=...)`` name (add a rule here)."""


class AerialEncoder(nn.Module):
    """Aerial tile -> unit descriptor: ResNet-18, GeM, MLP (Linear, LayerNorm, ReLU, Linear), L2 norm.

    Args:
        weights: ResNet-18 weights, as :class:`ImageBackbone` takes them: None (random initialisation),
            "imagenet" (torchvision's IMAGENET1K_V1, cached or downloaded; an error naming the cache path
            when neither works) or a path to a state-dict file.
        layers: ResNet stages kept: 3 (through layer3, 256 channels, official) or 4 (layer4, 512).
        out_dim: descriptor width (256, the ground descriptor's).
        gem_p: initial GeM exponent (learnable).
        grid: 1 (GeM over the whole map, the paper's) or G > 1: GeM over each cell of a G x G grid,
            concatenated (C * G^2 wide) before the MLP, so the descriptor keeps the tile's layout; the
            counterpart of :class:`agplace.models.FusionManifold`'s ``grid`` on the ground side.

    Attributes:
        out_channels: descriptor width.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        layers: int = 3,
        out_dim: int = 256,
        gem_p: float = 3.0,
        grid: int = 1,
    ) -> None:
        super().__init__()
        if layers not in (3, 4):
            raise ValueError(f"AerialEncoder layers must be 3 or 4, got {layers}")
        if grid < 1:
            raise ValueError(f"AerialEncoder grid must be >= 1, got {grid}")
        self.backbone = ImageBackbone(weights, layers=layers)
        width = self.backbone.out_channels
        self.pool = GeM2d(width, p=gem_p)
        self.grid = int(grid)
        # Official MLP: the first Linear already maps to out_dim.
        self.mlp = nn.Sequential(
            nn.Linear(width * self.grid**2, out_dim), nn.LayerNorm(out_dim), nn.ReLU(), nn.Linear(out_dim, out_dim)
        )
        self.out_channels = int(out_dim)

    def forward(self, tiles: Tensor) -> Tensor:
        """tiles [B, 3, H, W] (ImageNet-normalised) -> unit descriptors [B, out_dim]."""
        features = self.backbone(tiles)[-1]
        if self.grid == 1:
            pooled = self.pool(features)
        else:
            pooled = grid_gem2d(features, self.pool.p, self.grid, self.pool.eps)
        return F.normalize(self.mlp(pooled), dim=-1)


class AerialModel(nn.Module):
    """One :class:`AerialEncoder` per map type; fuses the selected map types' descriptors.

    Args:
        encoders: map type -> encoder (names without dots); all with the same ``out_channels``.
        fuse: how several map types combine; ``"mean"`` (the only one): the L2-normalised mean of the
            per-type unit descriptors.

    Attributes:
        maptypes: the map types, in the given order.
        out_channels: descriptor width.
    """

    def __init__(self, encoders: Mapping[str, AerialEncoder], fuse: str = "mean") -> None:
        super().__init__()
        if not encoders:
            raise ValueError("AerialModel needs at least one map type encoder")
        if fuse not in FUSIONS:
            raise ValueError(f"unknown aerial fuse mode {fuse!r}; choose from {tuple(FUSIONS)}")
        bad = [name for name in encoders if not name or "." in name]
        if bad:
            raise ValueError(f"map type names must be non-empty and without dots, got {bad}")
        widths = {name: int(enc.out_channels) for name, enc in encoders.items()}
        if len(set(widths.values())) != 1:
            raise ValueError(f"all aerial encoders must have the same out_channels, got {widths}")
        self.encoders = nn.ModuleDict(dict(encoders))
        self.maptypes = tuple(encoders)
        self.fuse = fuse
        self.out_channels = next(iter(widths.values()))

    def descriptors(
        self, tiles: Mapping[str, Tensor], maptypes: Sequence[str] | None = None
    ) -> dict[str, Tensor]:
        """Per-map-type unit descriptors [B, D] for ``maptypes`` (default: every encoder's map type).

        ``tiles`` maps a map type to its tiles [B, 3, H, W]; extra entries are ignored.
        """
        maptypes = tuple(self.maptypes if maptypes is None else maptypes)
        if not maptypes:
            raise ValueError("maptypes must name at least one map type")
        unknown = [m for m in maptypes if m not in self.encoders]
        if unknown:
            raise ValueError(f"no aerial encoder for map types {unknown}; this model has {self.maptypes}")
        missing = [m for m in maptypes if m not in tiles]
        if missing:
            raise ValueError(f"tiles has no entry for map types {missing} (got {sorted(tiles)})")
        sizes = {m: int(tiles[m].shape[0]) for m in maptypes}
        if len(set(sizes.values())) != 1:
            raise ValueError(f"tiles of the map types must have one batch size, got {sizes}")
        return {m: self.encoders[m](tiles[m]) for m in maptypes}

    def forward(self, tiles: Mapping[str, Tensor], maptypes: Sequence[str] | None = None) -> Tensor:
        """tiles: map type -> [B, 3, H, W]; -> fused unit descriptors [B, D] (one map type: its own)."""
        return self.combine(self.descriptors(tiles, maptypes))

    def combine(self, per_type: Mapping[str, Tensor]) -> Tensor:
        """Fuse per-map-type unit descriptors {maptype: [B, D]} -> [B, D] by the ``fuse`` rule
        (:data:`FUSIONS`; ``mean``: the L2-normalised mean): the one place map types are fused, for training,
        validation and evaluation alike (descriptors computed once per map type are combined afterwards)."""
        if not per_type:
            raise ValueError("combine needs at least one map type's descriptors")
        return FUSIONS[self.fuse](list(per_type.values()))
