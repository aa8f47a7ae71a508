"""The optimiser and the learning-rate schedule a config injects (``model.optimizer``, ``model.lr_scheduler``).

The module forms the parameter groups (the image branch with the fusion and stage 2 at ``lr_image``, the voxel
branch at ``lr_voxel``, the aerial model at ``lr_aerial``: :func:`parameter_groups`) and hands them to the
configured optimiser, Lightning's ``OptimizerCallable`` form (``class_path`` + ``init_args`` without the
parameters): each group's ``lr`` overrides the optimiser's own. The schedule is a factory called with the
optimiser and the run's number of optimiser steps (Lightning's ``estimated_stepping_batches``), because a
decay to zero at the last step needs to know when that is::

    model:
      optimizer: {class_path: agplace.optim.Adam, init_args: {weight_decay: 0.0}}
      lr_scheduler: {class_path: agplace.optim.WarmupCosine, init_args: {warmup_steps: 0}}

Any ``torch.optim`` optimiser (``torch.optim.AdamW``, ``torch.optim.SGD`` ...) and any scheduler factory of
that signature can take their place.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import torch
from torch import nn

from .contract import BranchParameters

OptimizerFactory = Callable[[Iterable], torch.optim.Optimizer]
"""``optimizer(param_groups) -> Optimizer`` (Lightning's ``OptimizerCallable``)."""

SchedulerFactory = Callable[[torch.optim.Optimizer, int], torch.optim.lr_scheduler.LRScheduler]
"""``lr_scheduler(optimizer, total_steps) -> LRScheduler``, stepped once per optimiser step."""


class Adam(torch.optim.Adam):
    """torch's Adam (the paper's optimiser), with its fused kernel chosen by default where every parameter
    allows it: for 19 M parameters on a 2-core CPU the per-tensor loop took 1.6 s an update and the fused
    kernel 0.08 s. ``fused`` True or False forces the choice; the other arguments are torch's."""

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 weight_decay: float = 0.0, fused: bool | None = None) -> None:
        params = list(params)
        if fused is None:
            tensors = [p for g in params for p in (g["params"] if isinstance(g, dict) else [g])]
            fused = bool(tensors) and all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point
                                          for p in tensors)
        super().__init__(params, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay, fused=fused)


class WarmupCosine(torch.optim.lr_scheduler.LambdaLR):
    """Every group's learning rate times a factor: a linear warm-up over the first ``warmup_steps`` optimiser
    steps, then (``cosine``) a cosine decay to zero at ``total_steps``, else constant.

    Args:
        optimizer: the optimiser (given by the module).
        total_steps: the run's optimiser steps (given by the module: ``estimated_stepping_batches``).
        warmup_steps: linear warm-up steps (0: none; capped at ``total_steps``).
        cosine: decay along a cosine after the warm-up (False: the warm-up alone).
    """

    def __init__(self, optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int = 0,
                 cosine: bool = True) -> None:
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
        self.total_steps = max(1, int(total_steps))
        self.warmup_steps = min(int(warmup_steps), self.total_steps)
        self.cosine = bool(cosine)
        super().__init__(optimizer, self.factor)

    def factor(self, step: int) -> float:
        """The learning-rate factor at optimiser step ``step`` (0-based)."""
        warmup, total = self.warmup_steps, self.total_steps
        if step < warmup:
            return (step + 1) / warmup
        if not self.cosine:
            return 1.0
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def _trainable(params: Iterable[nn.Parameter]) -> list[nn.Parameter]:
    return [p for p in params if p.requires_grad]


def parameter_groups(ground: nn.Module, aerial: nn.Module, loss: nn.Module, ground_inputs: tuple[str, ...],
                     lr_image: float, lr_voxel: float, lr_aerial: float) -> list[dict]:
    """The optimiser's parameter groups, each ``{"params", "lr", "name"}``, empty ones left out: the ground
    model's ``"voxel"`` branch (:class:`~agplace.contract.BranchParameters`; without it: all of a model that
    reads only ``voxels``, none otherwise) at ``lr_voxel``, the rest of it (``"image+fusion"``) at
    ``lr_image``, the aerial model at ``lr_aerial`` and a loss's own parameters at ``lr_image``."""
    if isinstance(ground, BranchParameters):
        voxel = _trainable(ground.branch_parameters().get("voxel", []))
    else:
        voxel = _trainable(ground.parameters()) if tuple(ground_inputs) == ("voxels",) else []
    voxel_ids = {id(p) for p in voxel}
    groups = [{"params": [p for p in _trainable(ground.parameters()) if id(p) not in voxel_ids], "lr": lr_image,
               "name": "image+fusion"},
              {"params": voxel, "lr": lr_voxel, "name": "voxel"},
              {"params": _trainable(aerial.parameters()), "lr": lr_aerial, "name": "aerial"},
              {"params": _trainable(loss.parameters()), "lr": lr_image, "name": "loss"}]
    return [g for g in groups if g["params"]]
