"""The LightningModule: AGPlace training (MVMM + triplet over mined hard negatives) and validation recall.

Components are injected (ground model, aerial model, loss, hard-negative miner), so configs pick classes,
not string switches. Training: each query's positive is the tile centred on its own GNSS position;
negatives come from the miner the config's factory builds on the training frames (default: the paper's,
:class:`agplace.mining.HardNegativeMining`, a cache of random training tiles). Validation: ground
descriptors of the validation queries are searched among the aerial descriptors of the validation
frames; R@1/5/10 at ``eval_threshold`` metres are logged as ``val/R@1`` ... (gathered over ranks). The
test split is evaluated the same way (``test/R@K``) by ``train.py test``.
"""

from __future__ import annotations

import logging

import numpy as np
import pytorch_lightning as pl
import torch
from pytorch_lightning.trainer.states import TrainerFn
from torch import nn

from .batch_device import check_batch_device
from .common.conditions import N_DIHEDRAL
from .contract import (
    AerialNetwork,
    Batch,
    CameraOnlyPass,
    ContrastiveTerm,
    GroundNetwork,
    GroundOutput,
    LossBatch,
    Miner,
    MinerFactory,
    TrainingData,
    TrainingLoss,
    TripletMargin,
    VoxelInput,
    ground_inputs,
    reads_sensors,
)
from .data.candidate_tiles import CandidateTiles
from .data.datasets import TileDataset, dihedral_tile
from .data.road_negatives import MinedTiles
from .diagnostics import TrainingDiagnostics
from .ground_pass import describe_ground, describe_ground_drops
from .losses import AGPlaceLoss, MVMMLoss, TripletLoss
from .mining import HardNegativeMining, build_miner, rank_seed
from .optim import Adam, OptimizerFactory, SchedulerFactory, parameter_groups
from .precision import at_least_float32, autocast_off, float32_fields
from .resume import KEY as RESUME_KEY
from .resume import apply_rng_state, apply_training_state, training_state
from .sensor_dropout import camera_only_term, drop_sensors
from .sparse import voxelize
from .split_recall import SplitRecall
from .symmetry_pair import consistency, split_ground, turn_batch

logger = logging.getLogger(__name__)


class AGPlaceModule(SplitRecall, pl.LightningModule):
    """AGPlace's training and validation: the ground and aerial models, the loss, the mining and the
    optimiser settings (``model.*`` in the configs). Every component is a Protocol of :mod:`agplace.contract`;
    the module calls only what those declare.

    Args:
        ground: the ground model (:class:`~agplace.contract.GroundNetwork`): ``forward`` takes some of
            ``images`` [B,3,H,W], ``voxels`` and ``points`` (B clouds [N_i, >=3]) by name and returns a
            :class:`~agplace.contract.GroundOutput` (descriptor [B, C], and emb_2d, emb_3d, emb_fuse where it
            has them); it is fed only what it reads (an image-only model's clouds are never voxelised).
        aerial: the aerial model (:class:`~agplace.contract.AerialNetwork`), ``forward({maptype: [B,3,h,w]})
            -> [B, C]`` (L2-normalised), as wide as the ground descriptors.
        loss: any :class:`~agplace.contract.TrainingLoss`, ``loss(LossBatch) -> {"loss": total, <term>: ...}``;
            every term is logged as ``train/<term>`` (default :class:`AGPlaceLoss`: MVMM(10 m, 25 m, 0.01) +
            triplet(0.1), alpha 1).
        miner: the hard-negative mining, a :class:`~agplace.contract.MinerFactory` whose ``build(train_xy,
            embed)`` gives the :class:`~agplace.contract.Miner` at the start of fit (kept as ``self.mining``;
            the built miner is ``self.miner``, saved in checkpoints by :mod:`agplace.resume`); default
            :class:`~agplace.mining.HardNegativeMining` with the official settings (1000 candidates
            refreshed every 4000 queries, 10 negatives, none within 25 m).
        voxel_size: voxel edge in metres for voxelising the clouds (on the model's device).
        voxel_features: the voxels' input features (``ones``, ``position``, ...; a ground model with
            :class:`~agplace.contract.VoxelInput` checks its input width against them).
        lr_image: learning rate of the image branch, fusion and stage-2 (official 1e-5): every ground
            parameter outside the model's ``"voxel"`` branch (:func:`agplace.optim.parameter_groups`).
        lr_voxel: learning rate of the voxel branch (official 1e-4); a ground model that reads only the
            voxels is trained wholly at this rate.
        lr_aerial: learning rate of the aerial model (official 1e-5).
        optimizer: the optimiser, given the parameter groups (each with its learning rate): default
            :class:`agplace.optim.Adam`, the paper's; any ``torch.optim`` class by ``class_path``.
        lr_scheduler: ``lr_scheduler(optimizer, total_steps)``, stepped every optimiser step (e.g.
            :class:`agplace.optim.WarmupCosine`), or None for constant rates (the paper's).
        eval_threshold: metres: a validation query is found when a top-K tile lies this near (25).
        ks: the K of the validation recall (1, 5, 10).
        sensor_dropout: probability that a training query loses one sensor (the camera zeroed or the cloud
            emptied, each half of the time, as eval's ``--drop`` does), so that each branch must carry the
            place on its own and a failing sensor at test time is a condition seen in training (0: off).
        sensor_dropout_seed: seed of the sensor-dropout generator, the module's own (the miner seeds its
            own draws). Default 1: the seed it had when it was the mining seed (0) + 1, so runs trained
            before the miner became a component keep their numbers.
        camera_only_weight: weight of a second contrastive term on each training query's camera-only
            descriptor (its LiDAR failed, :class:`~agplace.contract.CameraOnlyPass`: the image maps are
            shared, only stage 1 and stage 2 run twice) against the same positives and mined tiles; queries
            whose camera sensor dropout removed are left out of it (0: off; needs a loss with a
            :class:`~agplace.contract.ContrastiveTerm`).
        diagnostics: attach :class:`agplace.diagnostics.TrainingDiagnostics` (triplet activity, descriptor
            spread, distinct top-1 tiles, chance recall, a warning when the descriptors collapse); a
            ``TrainingDiagnostics`` in the trainer's callbacks takes its place with its own settings.
        symmetry_consistency: None (off), or the weight of :mod:`agplace.symmetry_pair`'s term: every step
            also trains the batch turned by one more random symmetry of the square (cloud, camera raster,
            positives and mined negatives alike; the two symmetries' losses averaged) and adds this weight x
            the symmetric KL divergence between the two symmetries' softmax scores over the step's tiles,
            so that one pass scores as the test-time symmetries' mean does (0: the second symmetry without
            the term). Needs north-up clouds (``data.north_up``). About doubles a step's time.
        maptype_weight: with several map types, the weight of the loss computed again with each map type's
            own descriptors in the fused descriptors' place (the same queries, positives and mined
            negatives; the map types' losses averaged, each logged as ``train/maptype_<name>``), so that
            each map type alone (``eval.py --maptype satellite``) is trained as a database, not only
            through the fused mean (0: off). It adds only loss computations, no network pass.
    """

    def __init__(self, ground: nn.Module, aerial: nn.Module, loss: nn.Module | None = None,
                 miner: MinerFactory | None = None, voxel_size: float = 0.5,
                 voxel_features: tuple[str, ...] = ("ones",), lr_image: float = 1e-5, lr_voxel: float = 1e-4,
                 lr_aerial: float = 1e-5, optimizer: OptimizerFactory = Adam,
                 lr_scheduler: SchedulerFactory | None = None, eval_threshold: float = 25.0,
                 ks: tuple[int, ...] = (1, 5, 10), sensor_dropout: float = 0.0, sensor_dropout_seed: int = 1,
                 diagnostics: bool = True, camera_only_weight: float = 0.0,
                 symmetry_consistency: float | None = None, maptype_weight: float = 0.0) -> None:
        super().__init__()
        loss = loss if loss is not None else AGPlaceLoss(MVMMLoss(), TripletLoss())
        miner = miner if miner is not None else HardNegativeMining()
        self._check_components(ground, aerial, loss, miner, voxel_size, voxel_features)
        if not 0.0 <= sensor_dropout <= 1.0:
            raise ValueError(f"sensor_dropout must lie in [0, 1], got {sensor_dropout}")
        if camera_only_weight < 0:
            raise ValueError(f"camera_only_weight must be >= 0, got {camera_only_weight}")
        if symmetry_consistency is not None and not symmetry_consistency >= 0:
            raise ValueError(f"symmetry_consistency must be None (off) or >= 0, got {symmetry_consistency}")
        if not maptype_weight >= 0:
            raise ValueError(f"maptype_weight must be >= 0, got {maptype_weight}")
        if camera_only_weight and not (isinstance(loss, ContrastiveTerm) and loss.contrastive is not None):
            raise ValueError("camera_only_weight needs a loss with a contrastive term "
                             "(e.g. configs/model/loss_agplace_infonce.yaml)")
        if camera_only_weight and not isinstance(ground, CameraOnlyPass):
            raise ValueError(f"camera_only_weight needs a ground model with forward_with_camera_only "
                             f"(agplace.contract.CameraOnlyPass); {type(ground).__name__} has none")
        self._ground_inputs = ground_inputs(ground)
        if sensor_dropout > 0 and not all(reads_sensors(self._ground_inputs).values()):
            logger.warning("model.sensor_dropout %g with a ground model that reads only %s: the drops of that "
                           "sensor leave its queries empty and the drops of the other one do nothing (set "
                           "model.sensor_dropout 0 for a single-sensor model)", sensor_dropout,
                           " + ".join(self._ground_inputs))
        self.save_hyperparameters(ignore=["ground", "aerial", "loss", "miner", "optimizer", "lr_scheduler"])
        self.ground, self.aerial, self.loss = ground, aerial, loss
        self.mining = miner
        self.optimizer_factory, self.scheduler_factory = optimizer, lr_scheduler
        self.miner: Miner | None = None  # built in on_fit_start, on the training frames
        self._resumed_state: dict | None = None  # a checkpoint's training state, until on_fit_start applies it
        self._candidates: CandidateTiles | None = None  # the miner's candidates' tiles, during fit
        # grid-database tiles drawn as extra contrastive negatives (data.grid_negatives), during fit
        self._grid_tiles, self._grid_xy, self._grid_count = None, None, 0
        self._bird_eye = False  # the camera images are bird's-eye rasters (data.camera_view: bev), set in fit
        self._val: dict[int, list] = {0: [], 1: []}  # agplace.split_recall: one split's descriptors
        self.last_eval: dict | None = None  # the last validation's descriptors and recall, for diagnostics

    @staticmethod
    def _check_components(ground, aerial, loss, miner, voxel_size: float, voxel_features) -> None:
        """Each component against its protocol (agplace.contract), and what they must agree on."""
        for name, value, proto in (("ground", ground, GroundNetwork), ("aerial", aerial, AerialNetwork),
                                   ("loss", loss, TrainingLoss), ("miner", miner, MinerFactory)):
            if not isinstance(value, proto):
                raise TypeError(f"model.{name} must be an agplace.contract.{proto.__name__} (see "
                                f"docs/extending.md), got {type(value).__name__}")
        if isinstance(ground, VoxelInput):
            ground.check_voxel_input(float(voxel_size), tuple(voxel_features))
        if ground.out_channels != aerial.out_channels:
            raise ValueError(f"the ground descriptors are {ground.out_channels} wide but the aerial descriptors "
                             f"{aerial.out_channels}: set each aerial encoder's out_dim (model.aerial.init_args."
                             f"encoders.<maptype>.init_args.out_dim) to {ground.out_channels}")

    # ------------------------------------------------------------------------------------------ ground
    def voxelize(self, points: list[torch.Tensor]):
        return voxelize(points, self.hparams.voxel_size, tuple(self.hparams.voxel_features), device=self.device)

    def describe_ground(self, images: torch.Tensor, points: list[torch.Tensor], drop: str = "none") -> GroundOutput:
        """The ground model on a batch (:func:`agplace.ground_pass.describe_ground`): images [B, 3, H, W],
        clouds B tensors [N_i, >=3] on any device; ``drop``: ``"image"``, ``"lidar"`` or ``"none"``."""
        return describe_ground(self.ground, self._ground_inputs, images, points, self.voxelize, self.device, drop)

    def describe_ground_drops(self, images: torch.Tensor, points: list[torch.Tensor],
                              drops: tuple[str, ...] = ("none",), failed_camera: dict | None = None
                              ) -> dict[str, GroundOutput]:
        """{drop: :meth:`describe_ground` ``(images, points, drop)``}, sharing the backbones' passes where the
        model can (:func:`agplace.ground_pass.describe_ground_drops`)."""
        return describe_ground_drops(self.ground, self._ground_inputs, images, points, self.voxelize, self.device,
                                     drops, failed_camera)

    def ground_descriptors(self, batch: Batch) -> GroundOutput:
        return self.describe_ground(batch["images"], batch["points"])

    # ------------------------------------------------------------------------------------------ fit
    def _train_tiles(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        """Tiles of training frames ``indices`` [N] as {maptype: [N, 3, h, w]} on the model's device: during
        fit from the candidate tiles the loader workers decoded (:mod:`agplace.data.candidate_tiles`),
        otherwise (a probe outside fit) loaded here. Either way the same tensors and the same symmetry draws."""
        if self._candidates is not None:
            return self._candidates.get(indices, self.device)
        ds = self._mined_database(self.trainer.datamodule)[0]
        items = [ds.tiles(int(i)) for i in indices.tolist()]
        return {m: torch.stack([it[m] for it in items]).to(self.device) for m in ds.maptypes}

    def _grid_negatives(self) -> tuple[dict[str, torch.Tensor] | None, torch.Tensor | None]:
        """({maptype: [G, 3, h, w]} on the model's device, positions [G, 2] float64 CPU) of G grid tiles drawn
        uniformly (the global torch generator, which a checkpoint restores), or (None, None) without them."""
        if self._grid_tiles is None:
            return None, None
        idx = torch.randint(len(self._grid_tiles), (self._grid_count,))
        items = [self._grid_tiles.tiles(int(i)) for i in idx.tolist()]
        tiles = {m: torch.stack([it[m] for it in items]).to(self.device) for m in self._grid_tiles.maptypes}
        return tiles, self._grid_xy[idx]

    @torch.no_grad()
    def _embed_train_tiles(self, indices: torch.Tensor, chunk: int = 64) -> torch.Tensor:
        """Aerial descriptors [N, C] of training tiles (eval mode, no gradient), for the miner's cache. The
        tiles embedded are the miner's new candidates: the loader workers load them (and the held tiles of
        the previous candidates are let go), so that the negatives mined from them are in memory."""
        if self._candidates is not None:
            self._candidates.retain(indices.tolist())
        was_training = self.aerial.training
        self.aerial.eval()
        out = [self.aerial(self._train_tiles(indices[i:i + chunk])) for i in range(0, len(indices), chunk)]
        self.aerial.train(was_training)
        return torch.cat(out)

    @staticmethod
    def _mined_database(dm: TrainingData) -> tuple:
        """(tiles, positions [N, 2]) of the miner's database: the data module's ``mined_tiles`` and ``mined_xy``
        where it has them (the training frames, then the town's road places with ``data.road_negatives``),
        else its training frames'."""
        tiles, xy = getattr(dm, "mined_tiles", None), getattr(dm, "mined_xy", None)
        return (dm.train_tiles, dm.train_xy) if tiles is None or xy is None else (tiles, xy)

    def on_fit_start(self) -> None:
        dm = self.trainer.datamodule
        if not isinstance(dm, TrainingData):
            raise TypeError(f"the data module {type(dm).__name__} lacks what training reads "
                            "(agplace.contract.TrainingData: train_xy, train_tiles, grid_tiles, grid_xy, "
                            "loader_workers, grid_negatives)")
        # the mined negatives' tiles are decoded in loader workers, as the batches are (data.num_workers);
        # training tiles that are not a TileDataset are loaded in the step
        self._close_candidates()
        mined_tiles, mined_xy = self._mined_database(dm)
        if isinstance(mined_tiles, (TileDataset, MinedTiles)):
            self._candidates = CandidateTiles(mined_tiles, num_workers=dm.loader_workers)
        # CPU, float64: indexed on the CPU with the mined indices (training_step), never with device tensors
        self._train_xy = torch.as_tensor(mined_xy, dtype=torch.float64)
        self._grid_tiles, self._grid_xy, self._grid_count = None, None, 0  # a fit without them draws none
        if dm.grid_tiles is not None:
            self._grid_tiles, self._grid_count = dm.grid_tiles, dm.grid_negatives
            self._grid_xy = torch.as_tensor(dm.grid_xy, dtype=torch.float64)
        self._bird_eye = bool(getattr(getattr(dm, "image_tf", None), "bird_eye", False))
        if self.hparams.symmetry_consistency is not None and not getattr(getattr(dm, "point_tf", None), "north_up",
                                                                         False):
            raise ValueError("model.symmetry_consistency needs north-up clouds (data.north_up: true): turning a "
                             "cloud in the vehicle frame and a north-up tile alike changes how they correspond")
        self.miner = self._build_miner(mined_xy)
        if not isinstance(self.miner, Miner):
            raise TypeError(f"{type(self.mining).__name__}.build returned {type(self.miner).__name__}, which lacks "
                            "mine, state_dict, load_state_dict or candidate_indices (agplace.contract.Miner)")
        # the draws are made on the CPU (the same on every device); under DDP each rank has its own stream,
        # rank 0 the configured seed itself (agplace.mining.rank_seed)
        self._sensor_gen = torch.Generator().manual_seed(rank_seed(self.hparams.sensor_dropout_seed,
                                                                   self.global_rank))
        # resuming: the miner and generator of the checkpoint (agplace.resume; its global random states are
        # set in on_load_checkpoint)
        apply_training_state(self, self._resumed_state)
        self._resumed_state = None
        resumed = self.miner.candidate_indices  # a resumed miner's cache: its tiles now
        if self._candidates is not None and isinstance(resumed, torch.Tensor) and len(resumed):
            self._candidates.retain(resumed.tolist())

    def teardown(self, stage: str) -> None:
        self._close_candidates()  # after every fit, a failed one too: stops the candidate loader's workers

    def _close_candidates(self) -> None:
        if self._candidates is not None:
            self._candidates.close()
        self._candidates = None

    def _build_miner(self, train_xy: np.ndarray) -> Miner:
        """The factory's miner for this process (:func:`agplace.mining.build_miner`: DDP ranks draw their own)."""
        return build_miner(self.mining, train_xy, self._embed_train_tiles, self.global_rank, self.trainer.world_size)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[RESUME_KEY] = training_state(self)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self._resumed_state = checkpoint.get(RESUME_KEY)  # the miner's: applied in on_fit_start, once it exists
        trainer = self._trainer
        if trainer is not None and trainer.state.fn == TrainerFn.FITTING:
            # the global random states now, before Lightning builds the training iterator (agplace.resume);
            # never when a checkpoint is only read (load_from_checkpoint, validate, test)
            apply_rng_state(self, self._resumed_state)

    # ------------------------------------------------------------------------------------------ training
    def training_step(self, batch: Batch, batch_idx: int) -> dict[str, torch.Tensor]:
        check_batch_device(batch, self.device, "training_step")
        hp = self.hparams
        camera_dropped = torch.zeros(len(batch["points"]), dtype=torch.bool, device=self.device)
        if hp.sensor_dropout > 0:
            batch, camera_dropped = drop_sensors(batch, hp.sensor_dropout, self._sensor_gen, self.device)
        b = len(batch["points"])
        turn = None  # the second symmetry (model.symmetry_consistency), drawn from the global generator
        if hp.symmetry_consistency is not None:
            turn = int(torch.randint(1, N_DIHEDRAL, (1,)))
            t_images, t_points, t_tiles = turn_batch(batch, turn, self._bird_eye)
        camera_only, g2 = None, None
        if hp.camera_only_weight:
            g, camera_only = self.ground.forward_with_camera_only(batch["images"], self.voxelize(batch["points"]))
            if turn is not None:
                g2 = self.describe_ground(t_images, t_points)
        elif turn is not None:  # both symmetries in one ground pass: one set of batch statistics
            g, g2 = split_ground(self.describe_ground(torch.cat([batch["images"], t_images]),
                                                      list(batch["points"]) + t_points), b)
        else:
            g = self.ground_descriptors(batch)
        xy = batch["xy"].to(torch.float64)
        # the miner takes the positions on the CPU and may return its indices on any device: they index the
        # CPU positions on the CPU and the aerial descriptors on the module's device
        neg_idx = self.miner.mine(g.descriptor.detach(), xy.cpu())  # [B, K] training-frame indices
        uniq, inverse = torch.unique(neg_idx.cpu(), return_inverse=True)
        grid_tiles, grid_xy = self._grid_negatives()  # extra contrastive negatives (data.grid_negatives)
        # positives, negatives (and grid tiles), in both symmetries, in ONE aerial forward: separate passes
        # would give BatchNorm different batch statistics for each, a shortcut that tells them apart without
        # looking at the place
        u = len(uniq)
        parts = [batch["tiles"], self._train_tiles(uniq)] + ([grid_tiles] if grid_tiles is not None else [])
        if turn is not None:
            parts += [t_tiles] + [{m: dihedral_tile(t, turn) for m, t in p.items()} for p in parts[1:]]
        per_type = self.aerial.descriptors({m: torch.cat([p[m] for p in parts]) for m in batch["tiles"]})
        aerial_all = self.aerial.combine(per_type)
        n_tiles = len(aerial_all) // (1 if turn is None else 2)
        aerial, aerial2 = aerial_all[:n_tiles], aerial_all[n_tiles:]
        positive, negatives = aerial[:b], aerial[b:b + u][inverse.to(self.device)]  # [B, C], [B, K, C]
        neg_xy = self._train_xy[neg_idx.cpu()].to(xy.device)
        pool_xy = self._train_xy[uniq] if grid_xy is None else torch.cat([self._train_xy[uniq], grid_xy])
        pool_xy = pool_xy.to(xy.device)
        # a positive cut off its query's centre (data.train_offset) sits at the query's position + offset
        pos_xy = xy + batch["offset"].to(xy) if "offset" in batch else None

        def symmetries_loss(tiles: torch.Tensor) -> dict[str, torch.Tensor]:
            """The loss with these aerial descriptors [n_tiles (x 2 with the second symmetry), C] in the
            tiles' place, averaged over the two symmetries where there are two."""
            first, second = tiles[:n_tiles], tiles[n_tiles:]
            out = self._loss(LossBatch(g, xy, first[:b], first[b:b + u][inverse.to(self.device)], neg_xy,
                                       pool=first[b:], pool_xy=pool_xy, positive_xy=pos_xy))
            if turn is None:
                return out
            out2 = self._loss(LossBatch(g2, xy, second[:b], second[b:b + u][inverse.to(self.device)], neg_xy,
                                        pool=second[b:], pool_xy=pool_xy, positive_xy=pos_xy))
            return {k: 0.5 * (v + out2[k]) for k, v in out.items() if k in out2}

        # the loss in float32 with autocast off (agplace.precision): the identity in a float32 run
        with autocast_off(self.device.type):
            out = symmetries_loss(aerial_all)
            if turn is not None:  # the agreement of the two symmetries
                term = consistency(*(at_least_float32(t) for t in (g.descriptor, aerial, g2.descriptor, aerial2)),
                                   temperature=self._consistency_temperature)
                out["symmetry_consistency"] = term
                out["loss"] = out["loss"] + hp.symmetry_consistency * term
            if hp.maptype_weight and len(per_type) > 1:  # each map type's own descriptor in the fused one's place
                alone = {m: symmetries_loss(d)["loss"] for m, d in per_type.items()}
                for m, value in alone.items():
                    out[f"maptype_{m}"] = value
                out["loss"] = out["loss"] + hp.maptype_weight * torch.stack(list(alone.values())).mean()
            if camera_only is not None:
                term = camera_only_term(self.loss.contrastive, camera_only.descriptor, ~camera_dropped, xy,
                                        positive, xy if pos_xy is None else pos_xy, aerial[b:], pool_xy)
                if term is not None:
                    out["contrastive_camera"] = term
                    out["loss"] = out["loss"] + hp.camera_only_weight * term
        for name, value in out.items():  # the total and whatever terms the loss returned
            self.log(f"train/{name}", value, prog_bar=name == "loss", batch_size=b)
        # what the diagnostics callback reads (agplace.diagnostics): the terms and the batch's descriptors
        return {"loss": out["loss"], "terms": {k: v.detach() for k, v in out.items() if k != "loss"},
                "ground": g.descriptor.detach(), "positive": positive.detach(), "negatives": negatives.detach()}

    def _loss(self, batch: LossBatch) -> dict[str, torch.Tensor]:
        """The configured loss on one symmetry's batch (float32 fields), its result checked."""
        out = self.loss(float32_fields(batch))
        if not isinstance(out, dict) or "loss" not in out:
            raise TypeError(f"loss {type(self.loss).__name__} returned {type(out).__name__}; a loss returns "
                            "{'loss': total, <term>: value, ...} (agplace.contract)")
        return out

    @property
    def _consistency_temperature(self) -> float:
        """The contrastive term's temperature where the loss has one (:class:`~agplace.contract.ContrastiveTerm`),
        else 0.1: the symmetry consistency compares the softmaxes the contrastive term trains."""
        term = self.loss.contrastive if isinstance(self.loss, ContrastiveTerm) else None
        return float(getattr(term, "temperature", 0.1))

    @property
    def triplet_margin(self) -> float:
        """The triplet margin of the loss (:class:`~agplace.contract.TripletMargin`; 0.1 for a loss without
        one), for the diagnostics."""
        return float(self.loss.triplet_margin) if isinstance(self.loss, TripletMargin) else 0.1

    def configure_callbacks(self):
        if not self.hparams.diagnostics or any(isinstance(c, TrainingDiagnostics) for c in self.trainer.callbacks):
            return []
        return [TrainingDiagnostics()]

    def configure_optimizers(self):
        """The configured optimiser over :func:`agplace.optim.parameter_groups`, and the schedule (if any)
        planned over the run's optimiser steps, stepped every step."""
        hp = self.hparams
        optimizer = self.optimizer_factory(parameter_groups(self.ground, self.aerial, self.loss, self._ground_inputs,
                                                            hp.lr_image, hp.lr_voxel, hp.lr_aerial))
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer, max(1, int(self.trainer.estimated_stepping_batches)))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
