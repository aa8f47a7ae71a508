"""Descriptor extraction for evaluation: ground queries (optionally with a failed sensor) and aerial tiles
(one descriptor set per map type, fused afterwards), in dataset order, with progress bars."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from agplace.models import drop_image, drop_lidar

if TYPE_CHECKING:  # agplace.module imports agplace.evaluation
    from agplace.module import AGPlaceModule

DROPS = ("none", "image", "lidar")


@torch.no_grad()
def ground_descriptors(module: AGPlaceModule, loader: DataLoader, drop: str = "none", progress: bool = True,
                       desc: str = "ground") -> np.ndarray:
    """Ground descriptors [N, D] float32 of every query in ``loader`` (row i = dataset index i).

    drop: ``"image"`` zeroes the camera, ``"lidar"`` empties the cloud (the paper's Table 2 sensor failure).
    """
    if drop not in DROPS:
        raise ValueError(f"unknown drop {drop!r}; choose one of {DROPS}")
    module.eval()
    out: np.ndarray | None = None
    for batch in tqdm(loader, desc=desc, disable=not progress, leave=False):
        images = batch["image"].to(module.device)
        voxels = module.voxelize(batch["points"])
        if drop == "image":
            images = drop_image(images)
        elif drop == "lidar":
            voxels = drop_lidar(voxels)
        d = module.ground(images, voxels).descriptor.float().cpu().numpy()
        if out is None:
            out = np.zeros((len(loader.dataset), d.shape[1]), np.float32)
        out[batch["index"].numpy()] = d
    if out is None:
        raise ValueError("no ground queries to describe (empty split)")
    return out


@torch.no_grad()
def aerial_descriptors(module: AGPlaceModule, loader: DataLoader, maptypes: Sequence[str], progress: bool = True,
                       desc: str = "aerial") -> dict[str, np.ndarray]:
    """Per-map-type unit descriptors {maptype: [N, D]} of every tile set in ``loader``."""
    module.eval()
    out: dict[str, np.ndarray] = {}
    for batch in tqdm(loader, desc=desc, disable=not progress, leave=False):
        tiles = {m: batch["tiles"][m].to(module.device) for m in maptypes}
        per_type = module.aerial.descriptors(tiles, maptypes)
        idx = batch["index"].numpy()
        for m, d in per_type.items():
            if m not in out:
                out[m] = np.zeros((len(loader.dataset), d.shape[1]), np.float32)
            out[m][idx] = d.float().cpu().numpy()
    if not out:
        raise ValueError("no aerial tiles to describe (empty database)")
    return out


def fuse_aerial(module: AGPlaceModule, per_type: dict[str, np.ndarray], maptypes: Sequence[str]) -> np.ndarray:
    """The aerial model's fusion of ``maptypes`` (e.g. satellite + road map, Table 6) -> [N, D]."""
    fused = module.aerial.combine({m: torch.from_numpy(per_type[m]) for m in maptypes})
    return fused.numpy().astype(np.float32)
