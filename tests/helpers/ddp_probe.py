"""A callback for the two-process DDP test (tests/test_training.py), named by class path in its config: at
the end of training every rank writes its miner's candidate draw and sensor-dropout generator state, and
all ranks write one checkpoint together (Lightning has every rank dump it, rank 0 writes the file)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytorch_lightning as pl


def _digest(t) -> str | None:
    return None if t is None else hashlib.sha256(t.detach().cpu().contiguous().numpy().tobytes()).hexdigest()


class RankDraws(pl.Callback):
    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.dirpath.mkdir(parents=True, exist_ok=True)
        miner = pl_module.miner
        out = {"rank": trainer.global_rank, "candidates": miner.candidate_indices.tolist(), "db": len(miner.db_xy),
               "n_candidates": miner.n_candidates, "seed": pl_module.mining.seed,
               "sensor_seed": pl_module.hparams.sensor_dropout_seed,
               "miner_generator": _digest(miner.generator.get_state()),
               "sensor_generator": _digest(pl_module._sensor_gen.get_state())}
        (self.dirpath / f"draws{trainer.global_rank}.json").write_text(json.dumps(out) + "\n")
        trainer.save_checkpoint(self.dirpath / "end.ckpt")
