"""Train AGPlace with PyTorch Lightning: ``python train.py fit --config configs/synthtown.yaml``.

Everything (model components, data, trainer, callbacks) comes from the YAML config and CLI overrides,
e.g. ``--trainer.max_epochs 5``, ``--trainer.strategy ddp --trainer.devices 2``, ``--data.root DIR``.
``python train.py fit --help`` lists every option; ``--print_config`` shows the resolved config.
Checkpoints are selected on the validation split (``val/R@1``), never on the test split.
"""

from __future__ import annotations

from pytorch_lightning.cli import LightningCLI

from agplace.data import AGDataModule
from agplace.module import AGPlaceModule


def report(cli: LightningCLI) -> None:
    """After ``fit``: the best validation recall and where its checkpoint is (rank 0 only)."""
    trainer = cli.trainer
    ckpt = trainer.checkpoint_callback
    if cli.subcommand != "fit" or not trainer.is_global_zero or ckpt is None:
        return
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    if metrics:
        print("last validation: " + ", ".join(f"{k} = {v:.1f}" for k, v in sorted(metrics.items())))
    if getattr(ckpt, "best_model_path", ""):
        score = ckpt.best_model_score
        print(f"best {ckpt.monitor} = {float(score):.1f} ({ckpt.best_model_path})" if score is not None
              else f"checkpoint: {ckpt.best_model_path}")


def main(args=None) -> LightningCLI:
    cli = LightningCLI(AGPlaceModule, AGDataModule, seed_everything_default=0, args=args,
                       save_config_kwargs={"overwrite": True})
    report(cli)
    return cli


if __name__ == "__main__":
    main()
