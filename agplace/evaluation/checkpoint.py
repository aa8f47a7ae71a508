"""A trained run for evaluation: the config's model and data module, with the checkpoint's weights.

The config (the YAML(s) ``train.py fit`` was given, plus any overrides) builds the model and the data
module exactly as training did; the checkpoint must then fit that model key for key and shape for shape.
A mismatch is an error that names the checkpoint, the config and the first differing keys, instead of a
silently half-loaded model. The backbones' pretrained ``weights`` (e.g. ImageNet) are not read when the
model is built here: the checkpoint replaces them all, so evaluating needs neither the file nor a network.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from agplace.checkpoint_io import UnsafeCheckpoint, load_checkpoint
from agplace.config_migration import read_migrated
from agplace.data import AGDataModule
from agplace.models import defer_pretrained_weights
from agplace.module import AGPlaceModule

logger = logging.getLogger(__name__)


class CheckpointMismatch(ValueError):
    """The checkpoint's weights do not fit the model the config builds."""


def build_from_config(configs: Sequence[str | Path], overrides: Sequence[str] = ()) -> tuple[AGPlaceModule,
                                                                                          AGDataModule]:
    """(module, datamodule) from LightningCLI configs and ``--key value`` overrides (no trainer is run).
    The backbones' pretrained weights are left unread (:func:`agplace.models.defer_pretrained_weights`):
    the module is built for a checkpoint's weights (:func:`load_weights`)."""
    from pytorch_lightning.cli import LightningCLI

    for c in configs:
        if not Path(c).is_file():
            raise FileNotFoundError(f"{c}: config file not found")
    args = [a for c in configs for a in ("--config", _config_arg(c))]
    args += [*overrides, "--trainer.logger", "false", "--trainer.callbacks", "null"]
    try:
        with defer_pretrained_weights():
            cli = parse_cli(LightningCLI, args)
    except (argparse.ArgumentError, TypeError) as e:  # an unknown key, a wrong type, a class refusing its values
        raise ValueError(f"{', '.join(str(c) for c in configs)}: {' '.join(str(e).split())}") from None
    return cli.model, cli.datamodule


RUN_ONLY_KEYS = ("ckpt_path", "weights_only")
"""Keys of a run's saved config (train.py's ``version_N/config.yaml``) that belong to the ``fit`` call,
not to the model or the data: an evaluation builds from that config without them."""


def _config_arg(path: str | Path) -> str:
    """A ``--config`` value for ``path``: the path itself, or for a run's saved config the YAML text
    without :data:`RUN_ONLY_KEYS`, and for a config of an earlier version the text rewritten to today's
    keys (:mod:`agplace.config_migration`, logged); jsonargparse takes a config as a path or as its text."""
    import yaml

    data, changes = read_migrated(path)
    if data is None:
        return str(path)  # the parser reports it, naming the file
    for change in changes:
        logger.warning("%s (a config of an earlier version): %s", path, change)
    if changes or any(k in data for k in RUN_ONLY_KEYS):
        return yaml.safe_dump({k: v for k, v in data.items() if k not in RUN_ONLY_KEYS}, sort_keys=False)
    return str(path)


def parse_cli(cli_class, args: Sequence[str]):
    """``cli_class`` (LightningCLI or a subclass) run on ``args`` alone, without a trainer run. LightningCLI
    warns when it is given ``args`` while ``sys.argv`` holds other words; here they are eval.py's own
    options, so that warning is wrong and is silenced."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
        return cli_class(AGPlaceModule, AGDataModule, run=False, args=list(args), save_config_callback=None,
                         seed_everything_default=0, parser_kwargs={"exit_on_error": False})


def load_weights(module: AGPlaceModule, ckpt: str | Path, configs: Sequence[str | Path] = ()) -> dict:
    """Load a Lightning checkpoint's ``state_dict`` into ``module`` (strict); returns the checkpoint's
    other entries (epoch, global_step, hyper_parameters, ...)."""
    ckpt = Path(ckpt)
    try:
        # weights only: a crafted pickle cannot run code (agplace.checkpoint_io)
        data = load_checkpoint(ckpt)
    except UnsafeCheckpoint as e:
        raise CheckpointMismatch(str(e)) from None
    if not isinstance(data, dict) or "state_dict" not in data:
        raise CheckpointMismatch(f"{ckpt}: no 'state_dict' (is it a Lightning checkpoint of train.py?)")
    theirs, ours = data["state_dict"], module.state_dict()
    missing = sorted(set(ours) - set(theirs))
    unexpected = sorted(set(theirs) - set(ours))
    shapes = sorted(f"{k}: checkpoint {tuple(theirs[k].shape)} vs config {tuple(ours[k].shape)}"
                    for k in set(ours) & set(theirs) if tuple(ours[k].shape) != tuple(theirs[k].shape))
    if missing or unexpected or shapes:
        cfg = ", ".join(str(c) for c in configs) or "the given config"
        parts = []
        for what, items in (("missing from the checkpoint", missing), ("not in the model", unexpected),
                            ("with other shapes", shapes)):
            if items:
                parts.append(f"{len(items)} weights {what} (e.g. {'; '.join(items[:3])})")
        raise CheckpointMismatch(f"{ckpt}: does not match the model built by {cfg}: " + ", ".join(parts))
    module.load_state_dict(theirs, strict=True)
    return {k: v for k, v in data.items() if k != "state_dict"}
