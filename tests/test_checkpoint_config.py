"""configs/trainer/checkpoint.yaml: the best checkpoint follows val/R@1, and last.ckpt is the run's latest
state even when the last epochs did not improve (Lightning's save_last alone would leave it at the last
improvement)."""

from pathlib import Path

import pytorch_lightning as pl
import torch
import yaml
from jsonargparse import ArgumentParser
from pytorch_lightning.callbacks import Callback
from pytorch_lightning.demos.boring_classes import BoringModel

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "trainer" / "checkpoint.yaml"


class WorseEachEpoch(BoringModel):
    """Validation R@1 that is best after the first epoch and falls afterwards."""

    def validation_step(self, batch, batch_idx):
        self.log("val/R@1", 50.0 - 10.0 * self.current_epoch)
        return super().validation_step(batch, batch_idx)


def _callbacks() -> list[Callback]:
    parser = ArgumentParser()
    parser.add_argument("--callbacks", type=list[Callback])
    cfg = parser.parse_object({"callbacks": yaml.safe_load(CONFIG.read_text())})
    return parser.instantiate(cfg).callbacks


def _fit(root: Path, **limits) -> pl.Trainer:
    trainer = pl.Trainer(default_root_dir=root, logger=False, callbacks=_callbacks(), enable_progress_bar=False,
                         limit_train_batches=4, limit_val_batches=2, enable_model_summary=False, **limits)
    trainer.fit(WorseEachEpoch())
    return trainer


def test_last_is_the_latest_state_and_best_the_best_epoch(tmp_path):
    trainer = _fit(tmp_path, max_epochs=3)
    ckpts = tmp_path / "checkpoints"
    best = list(ckpts.glob("best-*.ckpt"))
    assert [p.name for p in best] == ["best-epoch=0-step=4.ckpt"]
    last = torch.load(ckpts / "last.ckpt", map_location="cpu", weights_only=False)
    assert (last["epoch"], last["global_step"]) == (2, 12) == (trainer.current_epoch - 1, trainer.global_step)
    assert torch.load(best[0], map_location="cpu", weights_only=False)["global_step"] == 4


def test_a_run_stopped_before_any_validation_still_leaves_last(tmp_path):
    _fit(tmp_path, max_steps=2)
    last = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["global_step"] == 2
