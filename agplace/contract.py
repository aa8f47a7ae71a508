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

Every contract is a :class:`typing.Protocol` below: :class:`GroundNetwork`, :class:`AerialNetwork`,
:class:`TrainingLoss`, :class:`Miner` and :class:`MinerFactory`, :class:`TrainingData`; and the optional
capabilities a component may add (:class:`BranchParameters`, :class:`VoxelInput`, :class:`CameraOnlyPass`,
:class:`SharedDropPasses`, :class:`ContrastiveTerm`, :class:`TripletMargin`), which the module uses where a
component has them. The dataset tools' contracts (tile sources, frame readers) are Protocols of their own in
``datasets_tools/contract.py``: they speak of the tools' types, which agplace never imports.

A **loss** is any ``nn.Module`` called with one :class:`LossBatch` that returns a dict of 0-d tensors: the
total under ``"loss"`` and any named terms beside it; the module logs every term as ``train/<name>``
(:mod:`agplace.losses`: AGPlace's MVMM + triplet, a plain triplet loss, Sample4Geo's symmetric InfoNCE).
Under mixed precision the module hands a loss its :class:`LossBatch` in float32, with autocast off
(:mod:`agplace.precision`); in a float32 run the batch is passed as it is.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypedDict, runtime_checkable

import numpy as np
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


# ---------------------------------------------------------------------------------------------- components
@runtime_checkable
class GroundNetwork(Protocol):
    """A ground model: ``forward`` takes some of :data:`GROUND_INPUTS` by name (see the module docstring)
    and returns a :class:`GroundOutput` whose descriptor is ``out_channels`` wide. It may declare what it
    reads in a class attribute ``inputs``; otherwise its ``forward`` parameters say it (:func:`ground_inputs`)."""

    out_channels: int

    def __call__(self, **inputs: Any) -> GroundOutput: ...


@runtime_checkable
class AerialNetwork(Protocol):
    """An aerial model: ``{maptype: tiles [B, 3, h, w]}`` -> unit descriptors [B, out_channels], per map type
    (``descriptors``) and combined (``combine``, the one place map types are fused)."""

    maptypes: tuple[str, ...]
    out_channels: int

    def __call__(self, tiles: Mapping[str, Tensor]) -> Tensor: ...

    def descriptors(self, tiles: Mapping[str, Tensor], maptypes: Sequence[str] | None = None
                    ) -> dict[str, Tensor]: ...

    def combine(self, per_type: Mapping[str, Tensor]) -> Tensor: ...


@runtime_checkable
class TrainingLoss(Protocol):
    """A loss: one :class:`LossBatch` -> ``{"loss": total, <term>: value, ...}`` of 0-d tensors."""

    def __call__(self, batch: LossBatch) -> dict[str, Tensor]: ...


@runtime_checkable
class Miner(Protocol):
    """What :class:`agplace.module.AGPlaceModule` needs from a built miner: ``training_step`` mines the
    negatives of each batch, :mod:`agplace.resume` saves and restores the miner's state in checkpoints.

    Attributes:
        candidate_indices: LongTensor [M] (CPU) of the training tiles the miner embeds at its refreshes, which
            the module keeps decoded ahead of time (a resumed run's cache: its tiles at once), or None for a
            miner that draws from no such cache.
    """

    candidate_indices: Tensor | None

    def mine(self, query_desc: Tensor, query_xy: Tensor) -> Tensor:
        """Negatives of a batch: query descriptors [B, C] (detached, on the model's device; in the autocast
        dtype under mixed precision) and metric positions [B, 2] (float64, CPU) -> LongTensor [B, K] of
        training-database indices (K fixed per run, on either device: the module moves them), none of them
        the query's own place."""
        ...

    def state_dict(self) -> dict:
        """What a resumed run needs to mine as the uninterrupted run would; tensors, ints, floats, lists and
        dicts only (checkpoints load weights-only)."""
        ...

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output into a miner just built on the same database."""
        ...


@runtime_checkable
class MinerFactory(Protocol):
    """What ``model.miner`` names: the settings, and ``build`` to make the :class:`Miner` once the
    training database is known. ``build`` is left unannotated on purpose: jsonargparse checks a
    ``class_path`` against this signature and would require equal annotations; unannotated, a ``build``
    whose parameters are named ``db_xy`` and ``embed`` passes whatever its annotations."""

    def build(self, db_xy, embed):
        """``db_xy``: [Nd, 2] metric positions (float64 numpy array) of the training database;
        ``embed(indices: LongTensor [n]) -> Tensor [n, C]``: aerial descriptors of those tiles (eval mode, no
        gradient; costly, call it on a sample). Returns a :class:`Miner` of indices into ``db_xy``.

        A ``build`` may also take a keyword ``rank`` (optional, default 0): the module then passes the
        process's global rank, so that each DDP rank can seed its own draws (:func:`agplace.mining.rank_seed`)."""
        ...


@runtime_checkable
class TrainingData(Protocol):
    """What the module reads of the data module in a fit (:class:`agplace.data.AGDataModule` has it).

    Attributes:
        train_xy: [N, 2] float64 metric positions of the training frames (the miner's database).
        train_tiles: the training frames' tiles, ``tiles(i) -> {maptype: [3, h, w]}`` and ``maptypes``.
        grid_tiles: grid-database tiles drawn as extra contrastive negatives, or None; ``grid_xy`` [G, 2].
        loader_workers: the loader workers that also decode the mined negatives' tiles (0: in the step).
        grid_negatives: grid tiles drawn per training step (0 without ``grid_tiles``).

    Optional: ``mined_xy`` [M, 2] and ``mined_tiles``, the miner's database when it holds more than the
    training frames (their M >= N items first, then other places: ``data.road_negatives``); without them
    the miner's database is ``train_xy`` / ``train_tiles``.
    """

    train_xy: np.ndarray
    train_tiles: Any
    grid_tiles: Any
    grid_xy: np.ndarray | None

    @property
    def loader_workers(self) -> int: ...

    @property
    def grid_negatives(self) -> int: ...


# ---------------------------------------------------------------------------------------------- capabilities
@runtime_checkable
class BranchParameters(Protocol):
    """A ground model that names its branches' parameters: ``{"voxel": [...]}`` are trained at
    ``model.lr_voxel``, the rest at ``model.lr_image``. Without it every parameter is trained at
    ``lr_image``, or at ``lr_voxel`` for a model that reads only ``voxels``."""

    def branch_parameters(self) -> dict[str, list[nn.Parameter]]: ...


@runtime_checkable
class VoxelInput(Protocol):
    """A ground model that checks, at the module's construction, the voxels it will be given: the module's
    ``voxel_features`` (names, :mod:`agplace.sparse.voxelize`) on a grid of ``voxel_size`` metres (a
    ValueError naming the config key to change)."""

    def check_voxel_input(self, voxel_size: float, features: Sequence[str]) -> None: ...


@runtime_checkable
class CameraOnlyPass(Protocol):
    """A ground model that describes a batch and the same batch with its LiDAR failed from one pass of each
    backbone: ``(full, camera_only)`` GroundOutputs (``model.camera_only_weight`` needs it)."""

    def forward_with_camera_only(self, images: Tensor, voxels: Any) -> tuple[GroundOutput, GroundOutput]: ...


@runtime_checkable
class SharedDropPasses(Protocol):
    """A ground model reading images and voxels that describes several failed-sensor conditions of one
    batch with each backbone run once per real or failed input: ``{drop: GroundOutput}`` (evaluation)."""

    def forward_drops(self, images: Tensor, voxels: Any, drops: tuple[str, ...],
                      failed_camera: dict | None = None) -> dict[str, GroundOutput]: ...


@runtime_checkable
class ContrastiveTerm(Protocol):
    """A loss with a contrastive term ``contrastive(query [n, C], query_xy [n, 2], candidates [M, C],
    candidates_xy [M, 2]) -> 0-d``, or None (``model.camera_only_weight`` applies it to the camera's own
    descriptors)."""

    contrastive: Any


@runtime_checkable
class TripletMargin(Protocol):
    """A loss with a triplet term, whose margin the training diagnostics compare distances with."""

    @property
    def triplet_margin(self) -> float: ...
