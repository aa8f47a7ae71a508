"""The contract between the training module (and evaluation) and the models and losses it is given.

A **ground model** is any ``nn.Module`` whose ``forward`` takes some of the inputs :data:`GROUND_INPUTS` by
name (``images`` [B, 3, H, W], ImageNet-normalised; ``voxels``, a :class:`agplace.sparse.SparseTensor` of
batch size B; ``points``, the batch's raw clouds: a list of B float tensors [N_i, >=3], columns x, y, z
[, intensity, ...] in the loader's frame (north-up and cropped when the data config says so), on the
model's device, a failed LiDAR being an empty [0, C] tensor) and returns a :class:`GroundOutput`. It may
declare what it reads in a class attribute ``inputs`` (e.g. ``("images",)``); otherwise the names of its
``forward`` parameters say it. The module feeds it only those: an image-only model's batches are never
voxelised, and only a model that reads ``points`` is given the clouds (moved to its device).

An **aerial model** maps ``{maptype: tiles [B, 3, h, w]}`` to unit descriptors [B, D], and has
``maptypes``, ``out_channels``, ``descriptors(tiles, maptypes) -> {maptype: [B, D]}`` and
``combine(per_type) -> [B, D]`` (:class:`agplace.models.AerialModel`: the one place map types are fused).

A **loss** is any ``nn.Module`` called with one :class:`LossBatch` that returns a dict of 0-d tensors: the
total under ``"loss"`` and any named terms beside it; the module logs every term as ``train/<name>``
(:mod:`agplace.losses`: AGPlace's MVMM + triplet, a plain triplet loss, Sample4Geo's symmetric InfoNCE).
Under mixed precision the module hands a loss its :class:`LossBatch` in float32, with autocast off
(:mod:`agplace.precision`); in a float32 run the batch is passed as it is.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import TypedDict

from torch import Tensor, nn

GROUND_INPUTS = ("images", "voxels", "points")
"""What a ground model may read, by ``forward`` parameter name."""

LIDAR_INPUTS = ("voxels", "points")
"""The inputs that come from the LiDAR (a failed LiDAR empties both); ``images`` is the camera's."""


class Batch(TypedDict, total=False):
    """What the data module's loaders give the training module (``agplace.data.collate``), one spelling of
    every key; a dataset item has the same keys without the batch dimension (``points`` one cloud).

    Keys:
        images: [B, 3, H, W] float32 camera images, ImageNet-normalised (ground datasets).
        points: B clouds [N_i, >=3] float32 (x, y, z[, intensity ...]) in the loader's frame; the module
            voxelises them on its device (ground datasets).
        xy: [B, 2] float64 metric positions (UTM east, north, the dataset's zone offsets applied).
        index: [B] int64 rows of the split the items come from.
        tiles: {maptype: [B, 3, h, w]} aerial tiles (training pairs and tile datasets).
        offset: [B, 2] float64 metres from each query to its positive tile's centre, when training cuts the
            tile off the query's centre (``data.train_offset``).
    """

    images: Tensor
    points: list[Tensor]
    xy: Tensor
    index: Tensor
    tiles: dict[str, Tensor]
    offset: Tensor


def reads_sensors(inputs: tuple[str, ...] | list[str]) -> dict[str, bool]:
    """Which sensors a ground model with these ``inputs`` reads: ``{"camera": bool, "lidar": bool}``."""
    return {"camera": "images" in inputs, "lidar": any(i in LIDAR_INPUTS for i in inputs)}


@dataclass
class GroundOutput:
    """What a ground model returns; every field is [B, D] (D = 256 for AGPlace).

    Attributes:
        descriptor: the scene descriptor e_G used for retrieval.
        emb_2d: the image embedding e'_2D (MVMM term D_G2D), or None for a model without one.
        emb_3d: the point-cloud embedding e'_3D (MVMM term D_G3D), or None.
        emb_fuse: the fusion embedding e_fuse (or its substitute without stage 1), or None; no loss reads
            it (the MVMM and triplet terms take descriptor, emb_2d and emb_3d): it is returned for inspection.
    """

    descriptor: Tensor
    emb_2d: Tensor | None = None
    emb_3d: Tensor | None = None
    emb_fuse: Tensor | None = None


def ground_inputs(model: nn.Module) -> tuple[str, ...]:
    """The inputs a ground model reads: its ``inputs`` attribute, else its ``forward`` parameters that are in
    :data:`GROUND_INPUTS`; a TypeError names the model when it reads none or something else."""
    declared = getattr(model, "inputs", None)
    if declared is None:
        params = inspect.signature(model.forward).parameters
        declared = tuple(p for p in params if p in GROUND_INPUTS)
    declared = tuple(declared)
    unknown = [i for i in declared if i not in GROUND_INPUTS]
    if not declared or unknown:
        raise TypeError(f"ground model {type(model).__name__} must read some of {list(GROUND_INPUTS)} (forward "
                        f"parameters or an `inputs` attribute), got {list(declared)}")
    return declared


@dataclass
class LossBatch:
    """One training step's descriptors and positions, as every loss receives them.

    Attributes:
        ground: the queries' :class:`GroundOutput` (descriptor [B, C], modal embeddings where the model has
            them).
        ground_xy: [B, 2] query positions (metres).
        positive: [B, C] descriptor of each query's positive aerial tile.
        negatives: [B, K, C] mined negative aerial descriptors; ``negatives_xy`` [B, K, 2].
        pool: the distinct negative tiles [U, C] (negatives may repeat a tile), ``pool_xy`` [U, 2]: the
            candidates of in-batch contrastive terms besides the positives.
        positive_xy: [B, 2] positions of the positive tiles (default, as in training: each query's own
            position, where its positive tile is centred).
    """

    ground: GroundOutput
    ground_xy: Tensor
    positive: Tensor
    negatives: Tensor
    negatives_xy: Tensor
    pool: Tensor | None = None
    pool_xy: Tensor | None = None
    positive_xy: Tensor | None = None

    def __post_init__(self) -> None:
        if self.positive_xy is None:
            self.positive_xy = self.ground_xy
