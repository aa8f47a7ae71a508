"""A callback for DDP tests: each rank's weight digest when training ends."""

from __future__ import annotations

import json
from pathlib import Path

import pytorch_lightning as pl

from agplace.digest import state_digest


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
