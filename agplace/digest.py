"""A digest of a model's weights: equal digests, equal weights bit for bit (seeded runs, DDP ranks, a
resumed run against an uninterrupted one)."""

from __future__ import annotations

import hashlib

import torch


def state_digest(module: torch.nn.Module, buffers: bool = True) -> str:
    """SHA-256 over every parameter (and buffer, unless ``buffers=False``): name, dtype, shape, bytes."""
    h = hashlib.sha256()
    tensors = module.state_dict() if buffers else dict(module.named_parameters())
    for name, t in sorted(tensors.items()):
        t = t.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str((t.dtype, tuple(t.shape))).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()
