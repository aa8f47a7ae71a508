"""Train AGPlace with PyTorch Lightning: ``python train.py fit --config configs/synthtown.yaml``.

Everything (model components, data, trainer, callbacks) comes from the YAML config and CLI overrides,
e.g. ``--trainer.max_epochs 5``, ``--trainer.strategy ddp --trainer.devices 2``, ``--data.root DIR``.
``python train.py fit --help`` lists every option; ``--print_config`` shows the resolved config.
Checkpoints are selected on the validation split (``val/R@1``), never on the test split.
A checkpoint given with ``--ckpt_path`` is loaded weights-only (``agplace.checkpoint_io``): a crafted file
cannot run code, it is refused in one line. Mistakes (an unknown option, a value of the wrong type, a
negative batch size, a bad dataset file) are one ``error:`` line and exit status 2, not a usage dump or a
traceback.
"""

from __future__ import annotations

import argparse
import sys

from pytorch_lightning.cli import LightningCLI

from agplace.checkpoint_io import UnsafeCheckpoint, allow_checkpoint_classes, load_checkpoint
from agplace.data import AGDataModule, DatasetError, SampleError, error_line
from agplace.module import AGPlaceModule


class ConfigError(Exception):
    """A config value that the model, data module or trainer refused when built from it."""


class AGPlaceCLI(LightningCLI):
    """LightningCLI whose subcommands load ``--ckpt_path`` weights-only, after checking it with
    :func:`agplace.checkpoint_io.load_checkpoint` (one line naming the file when it is refused)."""

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        ckpt = self.config[sub].get("ckpt_path") if sub else None
        if ckpt:
            if self.config[sub].get("weights_only") is False:
                sys.exit(f"error: --weights_only false: {ckpt} is loaded weights-only (a checkpoint must not "
                         "run code when it is read)")
            try:
                load_checkpoint(ckpt)
            except (FileNotFoundError, UnsafeCheckpoint) as e:
                sys.exit(f"error: --ckpt_path: {e}")

    def instantiate_classes(self) -> None:
        try:
            super().instantiate_classes()
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{type(e).__name__}: {' '.join(str(e).split())}") from None

    def _run(self, name: str, model, datamodule=None, **kwargs) -> None:
        kwargs["weights_only"] = True
        getattr(self.trainer, name)(model, datamodule=datamodule, **kwargs)

    def fit(self, model, datamodule=None, **kwargs) -> None:
        self._run("fit", model, datamodule, **kwargs)

    def validate(self, model, datamodule=None, **kwargs) -> None:
        self._run("validate", model, datamodule, **kwargs)

    def test(self, model, datamodule=None, **kwargs) -> None:
        self._run("test", model, datamodule, **kwargs)

    def predict(self, model, datamodule=None, **kwargs) -> None:
        self._run("predict", model, datamodule, **kwargs)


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
    """Run the CLI on ``args`` (default: sys.argv); a user mistake exits with status 2 and one line."""
    allow_checkpoint_classes()
    try:
        cli = AGPlaceCLI(AGPlaceModule, AGDataModule, seed_everything_default=0, args=args,
                         save_config_kwargs={"overwrite": True}, parser_kwargs={"exit_on_error": False})
    except argparse.ArgumentError as e:
        print(f"error: {' '.join(str(e).split())} (`train.py fit --help` lists the options)", file=sys.stderr)
        sys.exit(2)
    except (ConfigError, DatasetError, SampleError) as e:
        print(f"error: {error_line(e)}", file=sys.stderr)
        sys.exit(2)
    report(cli)
    return cli


if __name__ == "__main__":
    main()
