"""Refusing a batch that is not on the module's device, with the name of the first tensor that is elsewhere."""

from __future__ import annotations

import torch

from .contract import Batch


def same_device(a: torch.device, b: torch.device) -> bool:
    """Whether two devices are the same one (``cuda`` without an index matches any ``cuda:N``)."""
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def _batch_tensors(value, name: str):
    """(name, tensor) for every tensor in a batch (dicts, lists, tuples), names as ``['tiles']['satellite']``."""
    if isinstance(value, torch.Tensor):
        yield name, value
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _batch_tensors(v, f"{name}[{k!r}]")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _batch_tensors(v, f"{name}[{i}]")


def check_batch_device(batch: Batch, device: torch.device, where: str) -> None:
    """Refuse a batch that is not on the module's ``device``, naming the first tensor that is elsewhere.

    Every tensor of the batch must be on ``device``, except the clouds (``batch['points']``), which may also
    be on the CPU: they are voxelised onto the module's device (:meth:`AGPlaceModule.voxelize`), or moved
    there for a ground model that reads ``points`` (:meth:`AGPlaceModule.describe_ground`). Lightning
    moves each batch to the module's device before the step; a direct caller of ``training_step`` /
    ``validation_step`` must do the same (``module.transfer_batch_to_device(batch, module.device, 0)``).
    Without this check such a batch fails deep inside an operation, with an error that names neither."""
    for name, t in _batch_tensors(batch, "batch"):
        if same_device(t.device, device):
            continue
        if name.startswith("batch['points']") and t.device.type == "cpu":
            continue
        raise RuntimeError(f"{where}: {name} is on {t.device} but the module is on {device}: move the batch to "
                           "the module's device first (Lightning does; a direct caller can use "
                           "module.transfer_batch_to_device(batch, module.device, 0))")
