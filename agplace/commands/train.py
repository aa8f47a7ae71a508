"""Train AGPlace with PyTorch Lightning: ``agplace-train fit --config synthtown`` (in a clone also
``python train.py fit --config configs/synthtown.yaml``).

Everything (model components, data, trainer, callbacks) comes from the YAML config and CLI overrides,
e.g. ``--trainer.max_epochs 5``, ``--trainer.strategy ddp --trainer.devices 2``, ``--data.root DIR``.
``agplace-train fit --help`` lists every option; ``--print_config`` shows the resolved config. A
``--config`` value is a path or the name of a config the package ships (:mod:`agplace.commands.configs`).
Checkpoints are selected on the validation split (``val/R@1``), never on the test split.
A checkpoint given with ``--ckpt_path`` is loaded weights-only (``agplace.checkpoint_io``): a crafted file
cannot run code, it is refused in one line. Mistakes (an unknown option, a value of the wrong type, a
negative batch size, a bad dataset file, ``weights: imagenet`` when torchvision's ImageNet file can be
neither found in the torch hub cache nor downloaded) are one ``error:`` line and exit status 2, not a usage
dump or a traceback. With ``--ckpt_path`` the backbones' pretrained ``weights`` are not read: the
checkpoint replaces every weight.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
from pathlib import Path

from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO
from pytorch_lightning.cli import LightningCLI

from agplace import __version__
from agplace.checkpoint_io import (
    AtomicCheckpointIO,
    CheckpointNotSaved,
    UnsafeCheckpoint,
    allow_checkpoint_classes,
    clean_partial_checkpoints,
    load_checkpoint,
)
from agplace.common.files import disk_full
from agplace.data import AGDataModule, DatasetError, SampleError, error_line
from agplace.models import PretrainedWeightsUnavailable, defer_pretrained_weights
from agplace.module import AGPlaceModule

from .configs import ConfigNotFound, expand_config_args


def _usage_error(message: str) -> None:
    """Bad input: one ``error:`` line on stderr and exit status 2 (1 is for failures at run time)."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


class ConfigError(Exception):
    """A config value that the model, data module or trainer refused when built from it."""


class AGPlaceCLI(LightningCLI):
    """LightningCLI whose subcommands load ``--ckpt_path`` weights-only, after checking it with
    :func:`agplace.checkpoint_io.load_checkpoint` (one line naming the file when it is refused)."""

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        ckpt = self.config[sub].get("ckpt_path") if sub else None
        if ckpt == "last":  # Lightning would look in this run's new version_N/ only, find nothing, start over
            ckpt = str(resolve_last(self.config[sub]["trainer"]))
            self.config[sub]["ckpt_path"] = ckpt
            print(f"resuming from {ckpt}", file=sys.stderr)
        if ckpt:
            if self.config[sub].get("weights_only") is False:
                _usage_error(f"--weights_only false: {ckpt} is loaded weights-only (a checkpoint must not run "
                             "code when it is read)")
            try:
                load_checkpoint(ckpt)
            except (FileNotFoundError, UnsafeCheckpoint) as e:
                _usage_error(f"--ckpt_path: {e}")

    def instantiate_classes(self) -> None:
        sub = self.config.get("subcommand")
        resuming = bool(sub and self.config[sub].get("ckpt_path"))
        try:
            # a checkpoint replaces every weight: the ImageNet file is then neither needed nor downloaded
            with defer_pretrained_weights() if resuming else contextlib.nullcontext():
                super().instantiate_classes()
        except PretrainedWeightsUnavailable as e:
            raise ConfigError(str(e)) from None
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{type(e).__name__}: {' '.join(str(e).split())}") from None
        strategy = self.trainer.strategy
        if type(strategy.checkpoint_io) is TorchCheckpointIO:  # Lightning's default; a user's own plugin stays
            strategy.checkpoint_io = AtomicCheckpointIO()

    def _run(self, name: str, model, datamodule=None, **kwargs) -> None:
        kwargs["weights_only"] = True
        for root in dict.fromkeys(_checkpoint_roots(self.config[self.config["subcommand"]]["trainer"])):
            removed = clean_partial_checkpoints(root)
            if removed:
                print(f"removed {len(removed)} partial checkpoint file(s) under {root} left by a save that was "
                      "interrupted", file=sys.stderr)
        try:
            getattr(self.trainer, name)(model, datamodule=datamodule, **kwargs)
        except BaseException:
            drop_empty_log_dirs(self.trainer)
            raise

    def fit(self, model, datamodule=None, **kwargs) -> None:
        self._run("fit", model, datamodule, **kwargs)

    def validate(self, model, datamodule=None, **kwargs) -> None:
        self._run("validate", model, datamodule, **kwargs)

    def test(self, model, datamodule=None, **kwargs) -> None:
        self._run("test", model, datamodule, **kwargs)

    def predict(self, model, datamodule=None, **kwargs) -> None:
        self._run("predict", model, datamodule, **kwargs)


def _checkpoint_roots(trainer_cfg) -> list[Path]:
    """Where this config's runs keep checkpoints: each logger's ``save_dir/name``, each ModelCheckpoint's
    ``dirpath``, and the trainer's ``default_root_dir`` (or ./lightning_logs)."""
    roots = []
    loggers = trainer_cfg.get("logger")
    for lg in loggers if isinstance(loggers, list) else [loggers]:
        init = getattr(lg, "init_args", None)
        if init is not None and init.get("save_dir"):
            roots.append(Path(init.get("save_dir")) / str(init.get("name") or "lightning_logs"))
    for cb in trainer_cfg.get("callbacks") or []:
        init = getattr(cb, "init_args", None)
        if "ModelCheckpoint" in str(getattr(cb, "class_path", "")) and init is not None and init.get("dirpath"):
            roots.append(Path(init.get("dirpath")))
    root = trainer_cfg.get("default_root_dir")
    roots.append(Path(root) if root else Path("lightning_logs"))
    return roots


def resolve_last(trainer_cfg) -> Path:
    """``--ckpt_path last``: the newest ``last.ckpt`` of this config's runs (every run writes under a new
    ``version_N/``, so Lightning's own lookup, in the new run's folder, never finds one), or ``latest.ckpt``
    where a kill between Lightning's removal of the ``last.ckpt`` link and its re-creation left none. Run
    folders newer than it that hold no checkpoint (a run killed before its first save) are skipped with a
    note. Exits with one line when there is none: a resume that finds nothing must not quietly start over."""
    roots = list(dict.fromkeys(_checkpoint_roots(trainer_cfg)))
    found = [p for r in roots if r.is_dir() for p in r.rglob("*.ckpt")
             if p.is_file() and (p.name.startswith("last") or p.name.startswith("latest"))]
    if not found:
        print(f"error: --ckpt_path last: no last.ckpt under {', '.join(str(r) for r in roots)}; "
              "nothing to resume (leave out --ckpt_path to start a new run)", file=sys.stderr)
        sys.exit(2)
    chosen = max(found, key=lambda p: (p.stat().st_mtime_ns, p.name.startswith("last")))
    newer = [d for r in roots if r.is_dir() for d in r.glob("version_*")
             if d.is_dir() and d.stat().st_mtime_ns > chosen.stat().st_mtime_ns and not any(d.rglob("*.ckpt"))]
    for d in sorted(newer):
        print(f"note: --ckpt_path last: skipping {d}: it holds no checkpoint (a run stopped before its first "
              "save)", file=sys.stderr)
    return chosen


def drop_empty_log_dirs(trainer) -> None:
    """After a run that failed before its first step: remove the ``version_N/`` its loggers created when
    it holds nothing but what the failed start wrote (no checkpoint)."""
    if trainer is None or trainer.global_step > 0 or not trainer.is_global_zero:
        return
    for lg in trainer.loggers:
        d = getattr(lg, "log_dir", None)
        if not d or not Path(d).is_dir():
            continue
        files = [p for p in Path(d).rglob("*") if p.is_file()]
        if all(p.name in ("config.yaml", "hparams.yaml", "metrics.csv") for p in files):
            shutil.rmtree(d, ignore_errors=True)
            for parent in list(Path(d).parents)[:2]:  # logs/, then the run root, when they are left empty
                if parent.is_dir() and not any(parent.iterdir()):
                    parent.rmdir()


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


def main(args=None, prog: str = "train.py") -> LightningCLI:
    """Run the CLI on ``args`` (default: sys.argv); a user mistake exits with status 2 and one line."""
    args = list(sys.argv[1:] if args is None else args)
    if args[:1] in (["--version"], ["-V"]):
        print(f"{prog} {__version__}")
        sys.exit(0)
    allow_checkpoint_classes()
    try:
        args = expand_config_args(args)
    except ConfigNotFound as e:
        _usage_error(str(e))
    try:
        cli = AGPlaceCLI(AGPlaceModule, AGDataModule, seed_everything_default=0, args=args,
                         save_config_kwargs={"overwrite": True}, parser_kwargs={"exit_on_error": False})
    except argparse.ArgumentError as e:
        print(f"error: {' '.join(str(e).split())} (`{prog} fit --help` lists the options)", file=sys.stderr)
        sys.exit(2)
    except (ConfigError, DatasetError, SampleError) as e:
        print(f"error: {error_line(e)}", file=sys.stderr)
        sys.exit(2)
    except CheckpointNotSaved as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    except OSError as e:
        if not disk_full(e):
            raise
        print(f"error: {disk_full(e)}; `--ckpt_path last` then resumes from the latest checkpoint", file=sys.stderr)
        sys.exit(1)
    report(cli)
    return cli


def cli() -> None:
    """The ``agplace-train`` console script."""
    main(prog="agplace-train")
