"""Training callbacks beyond Lightning's own."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytorch_lightning as pl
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


class WeightDigest(pl.Callback):
    """Writes ``<dir>/rank<R>.json`` with the digest of the model's weights when training ends, so that
    DDP runs can be checked for ranks that drifted apart: the parameters must end identical. BatchNorm
    running statistics are per rank between DDP's buffer broadcasts, so they are digested separately."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.dirpath.mkdir(parents=True, exist_ok=True)
        out = {"rank": trainer.global_rank, "world_size": trainer.world_size, "step": trainer.global_step,
               "digest": state_digest(pl_module, buffers=False), "with_buffers": state_digest(pl_module)}
        (self.dirpath / f"rank{trainer.global_rank}.json").write_text(json.dumps(out) + "\n")
