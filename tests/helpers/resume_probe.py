"""Callbacks for the kill-and-resume tests (tests/test_resume.py), named by class path on the train.py command
line: each training step's loss, and a kill at a chosen batch (an exception, after the checkpoints of the
epochs before it were written)."""

from __future__ import annotations

import pytorch_lightning as pl


class Killed(Exception):
    """The simulated kill of a training run."""


class StepLosses(pl.Callback):
    """(global step, loss) of every training step; with ``kill_epoch`` >= 0, raises :class:`Killed` at the
    start of batch ``kill_batch`` of that epoch, as a kill there would stop the run."""

    def __init__(self, kill_epoch: int = -1, kill_batch: int = 0) -> None:
        self.kill_epoch, self.kill_batch = kill_epoch, kill_batch
        self.losses: list[tuple[int, float]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.current_epoch == self.kill_epoch and batch_idx == self.kill_batch:
            raise Killed(f"killed at epoch {trainer.current_epoch}, batch {batch_idx}")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append((int(trainer.global_step), float(outputs["loss"])))
