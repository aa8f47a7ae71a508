"""The ground (query) model: image + voxels -> scene descriptor e_G, with its parts for the MVMM loss.

e_G = lambda_fuse * e_fuse + lambda' * (e'_2D + e'_3D) (paper eq. 12; official weights 1.0 and 0.1).
Either stage can be left out (``None``) for the paper's Table 4 ablation:

- without stage 1 there is no e_fuse: stage 2 (built with ``fusion_dim=None``) decodes the last-level
  maps without injection, e_G = lambda' * (e'_2D + e'_3D), and ``emb_fuse`` is the mean of the two
  modal embeddings (a joint vector beside the others, as with stage 1; no loss reads ``emb_fuse``);
- without stage 2, e'_2D is GeM of the last image map and e'_3D the voxel backbone's GeM of its final map
  (each projected to the embedding width where it differs), and e_G = lambda_fuse * e_fuse.

Normalisation: e_fuse is L2-normalised before it is injected and summed (``normalize_fusion``, as the
official implementation's default); the weighted sum is formed from that unit e_fuse and the raw modal
embeddings; then, with ``normalize``, all four outputs are L2-normalised, since the MVMM loss compares
each with L2-normalised aerial descriptors by Euclidean distance.

Sensor failure (the paper's Table 2): :func:`drop_image` and :func:`drop_lidar` build the degraded inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import fields
from functools import partial
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agplace.contract import GroundOutput
from agplace.models.fusion import FusionManifold, ODEUpdate, StateUpdate
from agplace.models.image_backbone import ImageBackbone
from agplace.models.pooling import GeM2d, projection
from agplace.models.stage2 import Stage2
from agplace.models.voxel_backbone import VoxelBackbone, VoxelBackboneOutput
from agplace.sparse import SparseTensor

CONFIG_KEY = "model.ground.init_args"
"""Where a :class:`GroundModel`'s arguments sit in a train.py config; its wiring errors name keys under it."""


def drop_image(images: Tensor) -> Tensor:
    """A failed camera: the same batch of images, all zeros, [B, 3, H, W]."""
    return torch.zeros_like(images)


def drop_lidar(voxels: SparseTensor) -> SparseTensor:
    """A failed LiDAR: a SparseTensor with the same batch size, width, stride and device but no voxels."""
    coords = voxels.coords.new_zeros((0, 4))
    feats = voxels.feats.new_zeros((0, voxels.num_channels))
    return SparseTensor(coords, feats, batch_size=voxels.batch_size, stride=voxels.stride)


class ModalPoolHeads(nn.Module):
    """The modal embeddings without stage 2: GeM of the last image map and the voxel GeM, projected.

    Args:
        channels_2d: width of the last image map.
        channels_3d: width of the voxel backbone's global descriptor.
        out_dim: embedding width (a Linear projects where a width differs).
    """

    def __init__(self, channels_2d: int, channels_3d: int, out_dim: int = 256) -> None:
        super().__init__()
        self.pool_2d = GeM2d(channels_2d, out_dim)
        self.proj_3d = projection(channels_3d, out_dim)
        self.out_dim = out_dim

    def forward(self, map_2d: Tensor, global_3d: Tensor) -> tuple[Tensor, Tensor]:
        """map_2d [B, C2, H, W], global_3d [B, C3] -> (e_2D [B, out_dim], e_3D [B, out_dim])."""
        return self.pool_2d(map_2d), self.proj_3d(global_3d)


FusionFactory = Callable[[Sequence[int], Sequence[int], int], FusionManifold]
"""How a :class:`GroundModel` gets its stage 1: ``fusion(channels_2d, channels_3d, dim)`` with the image and
voxel backbones' level widths and the embedding width (the class :class:`FusionManifold` itself, or in a
config a ``class_path`` whose ``init_args`` leave those three out)."""

Stage2Factory = Callable[[int, int, int | None, int], Stage2]
"""How a :class:`GroundModel` gets its stage 2: ``stage2(channels_2d, channels_3d, fusion_dim, out_dim)`` with
the backbones' last widths, e_fuse's width (``None`` without stage 1: nothing to inject) and the embedding
width (the class :class:`Stage2`, or a ``class_path`` whose ``init_args`` leave those four out)."""


class GroundModel(nn.Module):
    """AGPlace's multi-modal ground model, from injected components.

    The fusion manifold and stage 2 are built here, from the widths the backbones and ``embedding_dim``
    decide: a config names their classes and their own settings, never a width (the "w/o stage 1"
    ablation is the one key ``fusion: null``).

    Args:
        image_backbone: multi-level image encoder (``level_channels``, ``out_channels``), e.g.
            :class:`ImageBackbone`.
        voxel_backbone: :class:`VoxelBackbone` (``levels`` feed stage 1, ``final`` feeds stage 2).
        fusion: stage 1's :data:`FusionFactory`, or ``None`` for the "w/o stage 1" ablation (stage 2 is
            then built without the charts that inject e_fuse).
        stage2: stage 2's :data:`Stage2Factory`, or ``None`` for the "w/o stage 2" ablation.
        lambda_fuse: weight of e_fuse in e_G (1.0).
        lambda_modal: weight lambda' of e'_2D + e'_3D in e_G (0.1).
        normalize: L2-normalise the four outputs.
        normalize_fusion: L2-normalise e_fuse before it is injected and weighted (official default).
        embedding_dim: width D of every output (256): stage 1's ``dim``, stage 2's ``out_dim``.

    When stage 2 is used, the voxel backbone's own GeM (``voxel_backbone.pool``) is not part of the
    descriptor; its exponent is frozen so that no parameter is left without a gradient (DDP needs that).
    """

    inputs = ("images", "voxels")  # agplace.contract: what the module feeds it

    def __init__(
        self,
        image_backbone: nn.Module,
        voxel_backbone: VoxelBackbone,
        fusion: FusionFactory | None = FusionManifold,
        stage2: Stage2Factory | None = Stage2,
        lambda_fuse: float = 1.0,
        lambda_modal: float = 0.1,
        normalize: bool = True,
        normalize_fusion: bool = True,
        embedding_dim: int = 256,
    ) -> None:
        super().__init__()
        self.image_backbone = image_backbone
        self.voxel_backbone = voxel_backbone
        self.embedding_dim = int(embedding_dim)
        # stage 1 before stage 2: the order their weights are drawn in (seeded runs keep their numbers)
        self.fusion = None if fusion is None else fusion(
            tuple(image_backbone.level_channels), tuple(voxel_backbone.level_channels), self.embedding_dim)
        self.stage2 = None if stage2 is None else stage2(
            image_backbone.out_channels, voxel_backbone.out_channels,
            self.embedding_dim if self.fusion is not None else None, self.embedding_dim)
        self.lambda_fuse, self.lambda_modal = float(lambda_fuse), float(lambda_modal)
        self.normalize, self.normalize_fusion = normalize, normalize_fusion
        self.heads: ModalPoolHeads | None = None
        if self.stage2 is None:
            self.heads = ModalPoolHeads(
                image_backbone.out_channels, voxel_backbone.out_channels, self.embedding_dim
            )
        else:
            voxel_backbone.pool.p.requires_grad_(False)

    @property
    def out_channels(self) -> int:
        """The descriptor width D (:class:`agplace.contract.GroundNetwork`)."""
        return self.embedding_dim

    def branch_parameters(self) -> dict[str, list[nn.Parameter]]:
        """``{"voxel": the voxel backbone's parameters}`` (:class:`agplace.contract.BranchParameters`): the
        module trains them at ``lr_voxel`` and the rest at ``lr_image``."""
        return {"voxel": list(self.voxel_backbone.parameters())}

    def check_voxel_input(self, voxel_size: float, features: Sequence[str]) -> None:
        """Refuse voxels this model cannot read (:class:`agplace.contract.VoxelInput`): the voxel backbone's
        input width against the module's voxel ``features``, and a gridded stage 1's
        placement against the module's ``voxel_size``; each error names the config key to change."""
        self.voxel_backbone.check_input_width(features, f"{CONFIG_KEY}.voxel_backbone")
        fusion = self.fusion
        if fusion is not None and fusion.grid > 1 and abs(fusion.voxel_size - voxel_size) > 1e-9:
            raise ValueError(f"the fusion manifold's grid is placed with voxel_size {fusion.voxel_size} but the "
                             f"module voxelises at {voxel_size} (model.voxel_size): set "
                             f"{CONFIG_KEY}.fusion.init_args.voxel_size to {voxel_size}")

    def _unit(self, x: Tensor) -> Tensor:
        return F.normalize(x, dim=-1) if self.normalize else x

    def _check_batch(self, images: Tensor, voxels: SparseTensor) -> None:
        if images.ndim != 4 or images.shape[0] != voxels.batch_size:
            raise ValueError(
                f"images must be [B, 3, H, W] with B = voxels.batch_size = {voxels.batch_size}, "
                f"got shape {tuple(images.shape)}"
            )

    def forward(self, images: Tensor, voxels: SparseTensor) -> GroundOutput:
        """images [B, 3, H, W] (ImageNet-normalised), voxels: SparseTensor with batch size B
        -> :class:`GroundOutput`, each field [B, embedding_dim].

        Items without voxels (a dropped LiDAR) and all-zero images (a dropped camera) are valid input.
        """
        self._check_batch(images, voxels)
        return self._decode(self.image_backbone(images), self.voxel_backbone(voxels))

    def forward_with_camera_only(self, images: Tensor, voxels: SparseTensor) -> tuple[GroundOutput, GroundOutput]:
        """The batch as it is and the same batch with its LiDAR failed (:func:`drop_lidar`), from one pass of
        each backbone -> (full, camera only), each a :class:`GroundOutput` of [B, embedding_dim] fields.

        The image maps are shared by both views; the voxel backbone sees the clouds once, in a batch of 2B
        whose second half has no voxels, so its batch statistics are those of :meth:`forward`. In eval mode
        the two views equal ``forward(images, voxels)`` and ``forward(images, drop_lidar(voxels))``; only the
        fusion manifold and stage 2 run twice. For a training term on the camera's own descriptor.
        """
        self._check_batch(images, voxels)
        b = voxels.batch_size
        maps_2d = self.image_backbone(images)
        doubled = SparseTensor(voxels.coords, voxels.feats, batch_size=2 * b, stride=voxels.stride)
        both = self._decode([torch.cat([m, m]) for m in maps_2d], self.voxel_backbone(doubled))
        parts = {f.name: getattr(both, f.name) for f in fields(GroundOutput)}
        return GroundOutput(**{k: v[:b] for k, v in parts.items()}), GroundOutput(**{k: v[b:] for k, v in parts.items()})

    def forward_drops(self, images: Tensor, voxels: SparseTensor, drops: tuple[str, ...],
                      failed_camera: dict | None = None) -> dict[str, GroundOutput]:
        """{drop: forward with that sensor failed} for drops out of ``none``, ``image`` (camera zeroed,
        :func:`drop_image`), ``lidar`` (cloud emptied, :func:`drop_lidar`), each field [B, embedding_dim].

        Each backbone runs once on the real input and once on the failed one where a drop asks for it, and
        the decoders once per drop: in eval mode every output equals ``forward`` on that drop's input
        (evaluation of Table 2's rows in one pass). ``failed_camera``: a dict the caller keeps while the
        weights stay fixed (eval mode); the image maps of an all-zero batch depend on its shape alone, so
        they are computed once per shape and reused from it."""
        self._check_batch(images, voxels)
        maps = {}
        if {"none", "lidar"} & set(drops):
            maps["real"] = self.image_backbone(images)
        if "image" in drops:
            key = (tuple(images.shape), images.dtype, images.device)
            cache = failed_camera if failed_camera is not None else {}
            if key not in cache:
                cache[key] = self.image_backbone(drop_image(images))
            maps["failed"] = cache[key]
        vox = {}
        if {"none", "image"} & set(drops):
            vox["real"] = self.voxel_backbone(voxels)
        if "lidar" in drops:
            vox["failed"] = self.voxel_backbone(drop_lidar(voxels))
        inputs = {"none": ("real", "real"), "image": ("failed", "real"), "lidar": ("real", "failed")}
        return {d: self._decode(maps[inputs[d][0]], vox[inputs[d][1]]) for d in drops}

    def _decode(self, maps_2d: list[Tensor], vox: VoxelBackboneOutput) -> GroundOutput:
        """Stage 1, stage 2 and the descriptor from the image maps and the voxel backbone's output."""
        e_fuse = None
        if self.fusion is not None:
            e_fuse = self.fusion(maps_2d, vox.levels)
            if self.normalize_fusion:
                e_fuse = F.normalize(e_fuse, dim=-1)
        if self.stage2 is not None:
            e_2d, e_3d = self.stage2(maps_2d[-1], vox.final, e_fuse)
        else:
            e_2d, e_3d = self.heads(maps_2d[-1], vox.global_desc)
        modal = e_2d + e_3d
        if e_fuse is None:  # w/o stage 1
            descriptor, e_fuse = self.lambda_modal * modal, 0.5 * modal
        elif self.stage2 is None:  # w/o stage 2
            descriptor = self.lambda_fuse * e_fuse
        else:
            descriptor = self.lambda_fuse * e_fuse + self.lambda_modal * modal
        return GroundOutput(
            descriptor=self._unit(descriptor),
            emb_2d=self._unit(e_2d),
            emb_3d=self._unit(e_3d),
            emb_fuse=self._unit(e_fuse),
        )


def build_ground_model(
    image_weights: str | Path | None = None,
    voxel_in_channels: int = 1,
    update: type[StateUpdate] = ODEUpdate,
    direction: str = "last_to_first",
    stage1: bool = True,
    stage2: bool = True,
) -> GroundModel:
    """The paper-size AGPlace ground model (ResNet-18 to layer3, voxel planes 64/128/256, C = 256).

    ``update`` is the state-update class (default ODE, Euler 0.1 over [0, 1]); ``stage1`` / ``stage2``
    switch the stages for the Table 4 ablation. Configs may instead assemble :class:`GroundModel` directly.
    """
    image = ImageBackbone(image_weights)
    voxel = VoxelBackbone(in_channels=voxel_in_channels)
    fusion = partial(FusionManifold, update=update, direction=direction) if stage1 else None
    return GroundModel(image, voxel, fusion, Stage2 if stage2 else None)
