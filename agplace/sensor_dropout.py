"""Training with a failing sensor: per-query sensor dropout, and the contrastive term on the camera's own
descriptors (``model.sensor_dropout``, ``model.camera_only_weight``)."""

from __future__ import annotations

import torch

from .contract import Batch
from .losses import contrastive_candidates
from .precision import at_least_float32


def drop_sensors(batch: Batch, p: float, generator: torch.Generator, device: torch.device
                 ) -> tuple[Batch, torch.Tensor]:
    """The batch with, per query and with probability ``p``, the camera zeroed or the cloud emptied (half
    and half), and which queries lost their camera [B] bool on ``device``; the draws come from ``generator``
    on the CPU (the same draws whatever the device)."""
    b = len(batch["points"])
    drop = torch.rand(b, generator=generator) < p
    camera = torch.rand(b, generator=generator) < 0.5
    if not bool(drop.any()):
        return batch, torch.zeros(b, dtype=torch.bool, device=device)
    images = batch["images"].clone()
    lost_camera = (drop & camera).to(images.device)
    images[lost_camera] = 0.0
    points = [pts[:0] if bool(d and not c) else pts for pts, d, c in zip(batch["points"], drop.tolist(),
                                                                         camera.tolist())]
    return dict(batch, images=images, points=points), lost_camera


def camera_only_term(contrastive: torch.nn.Module, camera: torch.Tensor, keep: torch.Tensor, xy: torch.Tensor,
                     positive: torch.Tensor, positive_xy: torch.Tensor, pool: torch.Tensor, pool_xy: torch.Tensor
                     ) -> torch.Tensor | None:
    """The loss's ``contrastive`` term on the camera-only descriptors [B, C] at ``xy`` [B, 2] of the queries
    ``keep`` [B] bool against every positive [B, C] at ``positive_xy`` and the mined pool [U, C] (the kept
    queries' own positives first, :func:`agplace.losses.contrastive_candidates`); None when no query is
    kept. The descriptors are taken in float32 (agplace.precision)."""
    camera, positive, pool = (at_least_float32(t) for t in (camera, positive, pool))
    keep = keep.to(camera.device)
    if not bool(keep.any()):
        return None
    cand, cand_xy = contrastive_candidates(torch.cat([positive[keep], positive[~keep]]),
                                           torch.cat([positive_xy[keep], positive_xy[~keep]]), pool, pool_xy)
    return contrastive(camera[keep], xy[keep], cand, cand_xy)
