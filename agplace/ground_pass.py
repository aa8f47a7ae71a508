"""Feeding a ground model what it reads, with a sensor failed where asked (the paper's Table 2).

The module calls these with its ground model, the inputs that model reads (:func:`agplace.contract.
ground_inputs`), its voxeliser and its device; a model with :class:`~agplace.contract.SharedDropPasses`
describes several failed-sensor conditions of one batch with each backbone run once per input.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .common.conditions import DROPS
from .contract import GroundOutput, SharedDropPasses, reads_sensors
from .models.ground import drop_image, drop_lidar
from .sparse import SparseTensor

Voxelize = Callable[[list[torch.Tensor]], SparseTensor]
"""The module's voxeliser: B clouds [N_i, >=3] -> a SparseTensor of batch size B on the module's device."""


def _checked(out, ground: torch.nn.Module, where: str = "") -> GroundOutput:
    if not isinstance(out, GroundOutput):
        raise TypeError(f"ground model {type(ground).__name__}{where} returned {type(out).__name__}, not a "
                        "GroundOutput (agplace.contract)")
    return out


def _check_drops(drops) -> None:
    bad = [d for d in drops if d not in DROPS]
    if bad:
        raise ValueError(f"unknown drop {bad[0]!r}; choose none, image or lidar")


def describe_ground(ground: torch.nn.Module, inputs: tuple[str, ...], images: torch.Tensor,
                    points: list[torch.Tensor], voxelize: Voxelize, device: torch.device,
                    drop: str = "none") -> GroundOutput:
    """The ground model on images [B, 3, H, W] and clouds (B tensors [N_i, >=3], on any device), fed only the
    ``inputs`` it reads (``points``: the clouds moved to ``device``); ``drop``: ``"image"`` zeroes the camera,
    ``"lidar"`` empties the cloud, ``"none"``."""
    _check_drops([drop])
    fed = {}
    if "images" in inputs:
        fed["images"] = drop_image(images) if drop == "image" else images
    if "voxels" in inputs:
        voxels = voxelize(points)
        fed["voxels"] = drop_lidar(voxels) if drop == "lidar" else voxels
    if "points" in inputs:
        clouds = [p.to(device) for p in points]
        fed["points"] = [p[:0] for p in clouds] if drop == "lidar" else clouds
    return _checked(ground(**fed), ground)


def describe_ground_drops(ground: torch.nn.Module, inputs: tuple[str, ...], images: torch.Tensor,
                          points: list[torch.Tensor], voxelize: Voxelize, device: torch.device,
                          drops: tuple[str, ...] = ("none",), failed_camera: dict | None = None
                          ) -> dict[str, GroundOutput]:
    """{drop: :func:`describe_ground` with that drop} for every drop in ``drops``. A model with
    :class:`~agplace.contract.SharedDropPasses` that reads images and voxels has the clouds voxelised once
    and each backbone run once per batch (eval mode: the outputs equal one :func:`describe_ground` per drop);
    ``failed_camera``: a dict kept over the batches of one evaluation, in which it keeps the failed camera's
    image maps. For a model that does not read a sensor, that sensor's drop is its ``"none"`` output
    (computed once)."""
    _check_drops(drops)
    if not (isinstance(ground, SharedDropPasses) and set(inputs) == {"images", "voxels"}):
        # a failing sensor the model does not read changes nothing: that drop is described as "none", once
        sensors = reads_sensors(inputs)
        read = {"image": sensors["camera"], "lidar": sensors["lidar"]}
        same = {d: d if read.get(d, True) else "none" for d in drops}
        outs = {d: describe_ground(ground, inputs, images, points, voxelize, device, d)
                for d in dict.fromkeys(same.values())}
        return {d: outs[same[d]] for d in drops}
    if ground.training:
        raise RuntimeError("describe_ground_drops shares the backbones' passes: call it in eval mode")
    outs = ground.forward_drops(images, voxelize(points), tuple(drops), failed_camera)
    return {d: _checked(o, ground, ".forward_drops") for d, o in outs.items()}
