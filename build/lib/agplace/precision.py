"""Mixed precision helpers: what must run in float32 inside an autocast region.

Under ``--trainer.precision bf16-mixed`` / ``16-mixed`` Lightning runs the steps inside ``torch.autocast``:
matrix products and convolutions then produce bfloat16 / float16 tensors. The losses (distances of unit
descriptors, whose squares differ from 2 by less than half precision resolves; ``exp`` and ``log`` of
logits; the eps of 1e-12 under a square root, which is 0 in float16), the miner's descriptor distances,
the fusion manifold's ODE state and the sparse pooling sums are computed in float32 instead. On float32
tensors outside autocast every helper here is the identity (same tensor, same numbers), so a float32 run
is unchanged bit for bit.
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch
from torch import Tensor

__all__ = ["at_least_float32", "autocast_off", "float32_fields"]


def at_least_float32(t):
    """``t`` in float32 when it is a half-precision float tensor (float16, bfloat16); anything else as is
    (float32 / float64 tensors, integer tensors, None) - the same object, not a copy."""
    if isinstance(t, Tensor) and t.is_floating_point() and t.element_size() < 4:
        return t.float()
    return t


def float32_fields(obj):
    """A dataclass (e.g. :class:`agplace.contract.LossBatch`, ``GroundOutput``) with every half-precision
    tensor field, also inside nested dataclasses, in float32 (:func:`at_least_float32`); ``obj`` itself when
    nothing changes."""
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        new = float32_fields(value) if dataclasses.is_dataclass(value) else at_least_float32(value)
        if new is not value:
            changes[f.name] = new
    return dataclasses.replace(obj, **changes) if changes else obj


def autocast_off(device_type: str):
    """A context that disables autocast for ``device_type`` where it is on, and does nothing otherwise."""
    if device_type in ("cpu", "cuda", "xpu", "mps") and torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type, enabled=False)
    return contextlib.nullcontext()
