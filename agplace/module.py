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

import inspect
import logging
import math

import numpy as np
import pytorch_lightning as pl
import torch
from pytorch_lightning.trainer.states import TrainerFn
from torch import nn

from .common.conditions import DROPS
from .contract import Batch, GroundOutput, LossBatch, ground_inputs, reads_sensors
from .data.candidate_tiles import CandidateTiles
from .diagnostics import TrainingDiagnostics
from .losses import AGPlaceLoss, MVMMLoss, TripletLoss, contrastive_candidates
from .mining import HardNegativeMining, Miner, MinerFactory, rank_seed
from .models.ground import CONFIG_KEY as GROUND_KEY
from .models.ground import drop_image, drop_lidar
from .precision import at_least_float32, autocast_off, float32_fields
from .resume import KEY as RESUME_KEY
from .resume import apply_rng_state, apply_training_state, training_state
from .retrieval import recall_at_k
from .sparse import voxelize
from .sparse.voxelize import feature_width

logger = logging.getLogger(__name__)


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


def check_wiring(ground: nn.Module, aerial: nn.Module, voxel_size: float, voxel_features) -> None:
    """What the module's own arguments and its two models must agree on, refused at construction with the
    values and the config key to change (the ground model checks its own parts: ``GroundModel``)."""
    backbone = getattr(ground, "voxel_backbone", None)
    width = feature_width(voxel_features)
    if backbone is not None and getattr(backbone, "in_channels", width) != width:
        raise ValueError(f"model.voxel_features {list(voxel_features)} give {width} channels but the voxel "
                         f"backbone's in_channels is {backbone.in_channels}: set "
                         f"{GROUND_KEY}.voxel_backbone.init_args.in_channels to {width} (or change "
                         "model.voxel_features)")
    fusion = getattr(ground, "fusion", None)
    if getattr(fusion, "grid", 1) > 1 and abs(fusion.voxel_size - voxel_size) > 1e-9:
        raise ValueError(f"the fusion manifold's grid is placed with voxel_size {fusion.voxel_size} but the "
                         f"module voxelises at {voxel_size} (model.voxel_size): set "
                         f"{GROUND_KEY}.fusion.init_args.voxel_size to {voxel_size}")
    ours = getattr(ground, "embedding_dim", getattr(ground, "out_channels", None))
    theirs = getattr(aerial, "out_channels", None)
    if ours is not None and theirs is not None and ours != theirs:
        raise ValueError(f"the ground descriptors are {ours} wide but the aerial descriptors {theirs}: set "
                         f"each aerial encoder's out_dim (model.aerial.init_args.encoders.<maptype>.init_args."
                         f"out_dim) to {ours} (or the ground model's width, {GROUND_KEY}.embedding_dim)")


class AGPlaceModule(pl.LightningModule):
    """AGPlace's training and validation: the ground and aerial models, the loss, the mining and the
    optimiser settings (``model.*`` in the configs).

    Args:
        ground: the ground model (:mod:`agplace.contract`): ``forward`` takes some of ``images`` [B,3,H,W],
            ``voxels`` and ``points`` (B clouds [N_i, >=3]) by name and returns a
            :class:`~agplace.contract.GroundOutput` (descriptor [B, C], and emb_2d, emb_3d, emb_fuse where it
            has them); it is fed only what it reads (an image-only model's clouds are never voxelised).
        aerial: the aerial model, ``forward({maptype: [B,3,h,w]}) -> [B, C]`` (L2-normalised).
        loss: any loss of the contract, ``loss(LossBatch) -> {"loss": total, <term>: ...}``; every term is
            logged as ``train/<term>`` (default :class:`AGPlaceLoss`: MVMM(10 m, 25 m, 0.01) + triplet(0.1),
            alpha 1).
        miner: the hard-negative mining, a :class:`~agplace.mining.MinerFactory` whose ``build(train_xy,
            embed)`` gives the :class:`~agplace.mining.Miner` at the start of fit (kept as ``self.mining``;
            the built miner is ``self.miner``, saved in checkpoints by :mod:`agplace.resume`); default
            :class:`~agplace.mining.HardNegativeMining` with the official settings (1000 candidates
            refreshed every 4000 queries, 10 negatives, none within 25 m).
        voxel_size: voxel edge in metres for voxelising the clouds (on the model's device).
        voxel_features: the voxels' input features (``ones``, ``position``, ...; the voxel backbone's input
            width follows).
        lr_image: learning rate of the image branch, fusion and stage-2 (official 1e-5). A ground model
            without a voxel backbone is trained wholly at this rate.
        lr_voxel: learning rate of the voxel backbone (official 1e-4). A ground model that reads only the
            voxels is trained wholly at this rate.
        lr_aerial: learning rate of the aerial model (official 1e-5).
        weight_decay: AdamW's weight decay (0: the paper's Adam).
        eval_threshold: metres: a validation query is found when a top-K tile lies this near (25).
        ks: the K of the validation recall (1, 5, 10).
        warmup_steps: a linear learning-rate warm-up over this many first steps (0: none).
        cosine_schedule: after the warm-up, a cosine decay of the learning rates to zero at the last
            training step (off by default: the paper trains at constant rates).
        sensor_dropout: probability that a training query loses one sensor (the camera zeroed or the cloud
            emptied, each half of the time, as eval's ``--drop`` does), so that each branch must carry the
            place on its own and a failing sensor at test time is a condition seen in training (0: off).
        sensor_dropout_seed: seed of the sensor-dropout generator, the module's own (the miner seeds its
            own draws). Default 1: the seed it had when it was the mining seed (0) + 1, so runs trained
            before the miner became a component keep their numbers.
        camera_only_weight: weight of a second contrastive term on each training query's camera-only
            descriptor (its LiDAR failed, :meth:`GroundModel.forward_with_camera_only`: the image maps are
            shared, only stage 1 and stage 2 run twice) against the same positives and mined tiles; queries
            whose camera sensor dropout removed are left out of it. Sensor dropout alone trains the camera's
            own descriptor on a tenth of the queries; this trains it on all of them (0: off; needs the
            loss's ``contrastive`` term and a ground model with that method).
        diagnostics: attach :class:`agplace.diagnostics.TrainingDiagnostics` (triplet activity, descriptor
            spread, distinct top-1 tiles, chance recall, a warning when the descriptors collapse); a
            ``TrainingDiagnostics`` in the trainer's callbacks takes its place with its own settings.
    """

    def __init__(self, ground: nn.Module, aerial: nn.Module, loss: nn.Module | None = None,
                 miner: MinerFactory | None = None, voxel_size: float = 0.5,
                 voxel_features: tuple[str, ...] = ("ones",), lr_image: float = 1e-5, lr_voxel: float = 1e-4,
                 lr_aerial: float = 1e-5, weight_decay: float = 0.0, eval_threshold: float = 25.0,
                 ks: tuple[int, ...] = (1, 5, 10), warmup_steps: int = 0, cosine_schedule: bool = False,
                 sensor_dropout: float = 0.0, sensor_dropout_seed: int = 1, diagnostics: bool = True,
                 camera_only_weight: float = 0.0) -> None:
        super().__init__()
        miner = miner if miner is not None else HardNegativeMining()
        if not isinstance(miner, MinerFactory):
            raise TypeError(f"miner must be a mining factory with build(db_xy, embed) (agplace.mining."
                            f"MinerFactory), got {type(miner).__name__}")
        if not 0.0 <= sensor_dropout <= 1.0:
            raise ValueError(f"sensor_dropout must lie in [0, 1], got {sensor_dropout}")
        if camera_only_weight < 0:
            raise ValueError(f"camera_only_weight must be >= 0, got {camera_only_weight}")
        if camera_only_weight and getattr(loss, "contrastive", None) is None:
            raise ValueError("camera_only_weight needs a loss with a contrastive term "
                             "(e.g. configs/model/loss_agplace_infonce.yaml)")
        if camera_only_weight and not hasattr(ground, "forward_with_camera_only"):
            raise ValueError(f"camera_only_weight needs a ground model with forward_with_camera_only; "
                             f"{type(ground).__name__} has none")
        self._ground_inputs = ground_inputs(ground)
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
        check_wiring(ground, aerial, voxel_size, voxel_features)
        if sensor_dropout > 0 and not all(reads_sensors(self._ground_inputs).values()):
            logger.warning("model.sensor_dropout %g with a ground model that reads only %s: the drops of that "
                           "sensor leave its queries empty and the drops of the other one do nothing (set "
                           "model.sensor_dropout 0 for a single-sensor model)", sensor_dropout,
                           " + ".join(self._ground_inputs))
        self.save_hyperparameters(ignore=["ground", "aerial", "loss", "miner"])
        self.ground = ground
        self.aerial = aerial
        self.loss = loss if loss is not None else AGPlaceLoss(MVMMLoss(), TripletLoss())
        self.mining = miner
        self.miner: Miner | None = None  # built in on_fit_start, on the training frames
        self._candidates: CandidateTiles | None = None  # the miner's candidates' tiles, during fit
        # grid-database tiles drawn as extra contrastive negatives (data.grid_negatives), during fit
        self._grid_tiles, self._grid_xy, self._grid_count = None, None, 0
        self._val: dict[int, list] = {0: [], 1: []}
        self.last_eval: dict | None = None  # the last validation's descriptors and recall, for diagnostics

    # ------------------------------------------------------------------------------------------ helpers
    def voxelize(self, points: list[torch.Tensor]):
        return voxelize(points, self.hparams.voxel_size, tuple(self.hparams.voxel_features), device=self.device)

    def describe_ground(self, images: torch.Tensor, points: list[torch.Tensor], drop: str = "none") -> GroundOutput:
        """The ground model on a batch's images [B, 3, H, W] and clouds (B tensors [N_i, >=3], on any device),
        fed only the inputs it reads (``points``: the clouds moved to the module's device); ``drop``:
        ``"image"`` zeroes the camera, ``"lidar"`` empties the cloud (a failed sensor, the paper's Table 2),
        ``"none"``."""
        if drop not in DROPS:
            raise ValueError(f"unknown drop {drop!r}; choose none, image or lidar")
        inputs = {}
        if "images" in self._ground_inputs:
            inputs["images"] = drop_image(images) if drop == "image" else images
        if "voxels" in self._ground_inputs:
            voxels = self.voxelize(points)
            inputs["voxels"] = drop_lidar(voxels) if drop == "lidar" else voxels
        if "points" in self._ground_inputs:
            clouds = [p.to(self.device) for p in points]
            inputs["points"] = [p[:0] for p in clouds] if drop == "lidar" else clouds
        out = self.ground(**inputs)
        if not isinstance(out, GroundOutput):
            raise TypeError(f"ground model {type(self.ground).__name__} returned {type(out).__name__}, not a "
                            "GroundOutput (agplace.contract)")
        return out

    def describe_ground_drops(self, images: torch.Tensor, points: list[torch.Tensor],
                              drops: tuple[str, ...] = ("none",), failed_camera: dict | None = None
                              ) -> dict[str, GroundOutput]:
        """{drop: :meth:`describe_ground` ``(images, points, drop)``} for every drop in ``drops``. The clouds
        are voxelised once, and a ground model with ``forward_drops`` (AGPlace's) runs each backbone once
        per batch (eval mode: the outputs equal one :meth:`describe_ground` per drop); ``failed_camera``: a
        dict kept over the batches of one evaluation, in which it keeps the failed camera's image maps. For a
        model that does not read a sensor, that sensor's drop is its ``"none"`` output (computed once)."""
        bad = [d for d in drops if d not in DROPS]
        if bad:
            raise ValueError(f"unknown drop {bad[0]!r}; choose none, image or lidar")
        if not (hasattr(self.ground, "forward_drops") and set(self._ground_inputs) == {"images", "voxels"}):
            # a failing sensor the model does not read changes nothing: that drop is described as "none", once
            sensors = reads_sensors(self._ground_inputs)
            read = {"image": sensors["camera"], "lidar": sensors["lidar"]}
            same = {d: d if read.get(d, True) else "none" for d in drops}
            outs = {d: self.describe_ground(images, points, d) for d in dict.fromkeys(same.values())}
            return {d: outs[same[d]] for d in drops}
        if self.ground.training:
            raise RuntimeError("describe_ground_drops shares the backbones' passes: call it in eval mode")
        outs = self.ground.forward_drops(images, self.voxelize(points), tuple(drops), failed_camera)
        for o in outs.values():
            if not isinstance(o, GroundOutput):
                raise TypeError(f"ground model {type(self.ground).__name__}.forward_drops returned "
                                f"{type(o).__name__}, not a GroundOutput (agplace.contract)")
        return outs

    def ground_descriptors(self, batch: Batch) -> GroundOutput:
        return self.describe_ground(batch["images"], batch["points"])

    def _train_tiles(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        """Tiles of training frames ``indices`` [N] as {maptype: [N, 3, h, w]} on the model's device: during
        fit from the candidate tiles the loader workers decoded (:mod:`agplace.data.candidate_tiles`),
        otherwise (a probe outside fit) loaded here. Either way the same tensors and the same symmetry draws."""
        if self._candidates is not None:
            return self._candidates.get(indices, self.device)
        ds = self.trainer.datamodule.train_tiles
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

    def on_fit_start(self) -> None:
        dm = self.trainer.datamodule
        hp = self.hparams
        # the mined negatives' tiles are decoded in loader workers, as the batches are (data.num_workers);
        # a data module whose training tiles are not a TileDataset (no ``turn``) has them loaded in the step
        workers = int(getattr(getattr(dm, "hparams", None), "num_workers", 0) or 0)
        self._close_candidates()
        tiles = getattr(dm, "train_tiles", None)
        if tiles is not None and hasattr(tiles, "turn"):
            self._candidates = CandidateTiles(tiles, num_workers=workers)
        # CPU, float64: indexed on the CPU with the mined indices (training_step), never with device tensors
        self._train_xy = torch.as_tensor(dm.train_xy, dtype=torch.float64)
        grid = getattr(dm, "grid_tiles", None)
        self._grid_tiles, self._grid_xy, self._grid_count = None, None, 0  # a fit without them draws none
        if grid is not None:
            self._grid_tiles, self._grid_count = grid, int(dm.hparams.grid_negatives)
            self._grid_xy = torch.as_tensor(dm.grid_xy, dtype=torch.float64)
        self.miner = self._build_miner(dm.train_xy)
        if not isinstance(self.miner, Miner):
            raise TypeError(f"{type(self.mining).__name__}.build returned {type(self.miner).__name__}, which lacks "
                            "mine, state_dict, load_state_dict or candidate_indices (agplace.mining.Miner)")
        # the draws are made on the CPU (the same on every device); under DDP each rank has its own stream,
        # rank 0 the configured seed itself (agplace.mining.rank_seed)
        self._sensor_gen = torch.Generator().manual_seed(rank_seed(hp.sensor_dropout_seed, self.global_rank))
        # resuming: the miner and generator of the checkpoint (agplace.resume; its global random states are
        # set in on_load_checkpoint)
        apply_training_state(self, getattr(self, "_resumed_state", None))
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
        """The factory's miner for this process: a factory whose ``build`` takes ``rank`` is given the global
        rank, so that DDP ranks draw their own candidates (:class:`~agplace.mining.HardNegativeMining` seeds
        rank r with :func:`~agplace.mining.rank_seed`; rank 0 keeps the configured seed); one without it
        builds the same miner on every rank, which a multi-process run warns about."""
        build = self.mining.build
        try:
            takes_rank = "rank" in inspect.signature(build).parameters
        except (TypeError, ValueError):
            takes_rank = False
        if takes_rank:
            return build(train_xy, self._embed_train_tiles, rank=self.global_rank)
        if self.trainer.world_size > 1 and self.global_rank == 0:
            logger.warning("%s.build takes no rank: every one of the %d processes builds the same miner and draws "
                           "the same candidates; give build a `rank` parameter to seed each rank's draws "
                           "(docs/extending.md)", type(self.mining).__name__, self.trainer.world_size)
        return build(train_xy, self._embed_train_tiles)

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
    def _drop_sensors(self, batch: Batch) -> tuple[Batch, torch.Tensor]:
        """The batch with, per query and with probability ``sensor_dropout``, the camera zeroed or the cloud
        emptied (half and half), and which queries lost their camera [B] bool on the module's device; draws
        from the module's own seeded generator, on the CPU (the same draws whatever the device)."""
        p = self.hparams.sensor_dropout
        b = len(batch["points"])
        drop = torch.rand(b, generator=self._sensor_gen) < p
        camera = torch.rand(b, generator=self._sensor_gen) < 0.5
        if not bool(drop.any()):
            return batch, torch.zeros(b, dtype=torch.bool, device=self.device)
        images = batch["images"].clone()
        lost_camera = (drop & camera).to(images.device)
        images[lost_camera] = 0.0
        points = [pts[:0] if bool(d and not c) else pts for pts, d, c in zip(batch["points"], drop.tolist(),
                                                                             camera.tolist())]
        return dict(batch, images=images, points=points), lost_camera

    def _camera_only_term(self, camera: torch.Tensor, keep: torch.Tensor, xy: torch.Tensor, positive: torch.Tensor,
                          positive_xy: torch.Tensor, pool: torch.Tensor, pool_xy: torch.Tensor) -> torch.Tensor | None:
        """The contrastive term of the camera-only descriptors [B, C] at ``xy`` [B, 2] of the queries ``keep``
        [B] bool against every positive [B, C] at ``positive_xy`` and the mined pool [U, C] (the kept queries'
        own positives first, :func:`agplace.losses.contrastive_candidates`); None when no query is kept. The
        descriptors are taken in float32 (agplace.precision)."""
        camera, positive, pool = (at_least_float32(t) for t in (camera, positive, pool))
        keep = keep.to(camera.device)
        if not bool(keep.any()):
            return None
        cand, cand_xy = contrastive_candidates(torch.cat([positive[keep], positive[~keep]]),
                                               torch.cat([positive_xy[keep], positive_xy[~keep]]), pool, pool_xy)
        return self.loss.contrastive(camera[keep], xy[keep], cand, cand_xy)

    def training_step(self, batch: Batch, batch_idx: int) -> dict[str, torch.Tensor]:
        check_batch_device(batch, self.device, "training_step")
        camera_dropped = torch.zeros(len(batch["points"]), dtype=torch.bool, device=self.device)
        if self.hparams.sensor_dropout > 0:
            batch, camera_dropped = self._drop_sensors(batch)
        camera_only = None
        if self.hparams.camera_only_weight:
            g, camera_only = self.ground.forward_with_camera_only(batch["images"], self.voxelize(batch["points"]))
        else:
            g = self.ground_descriptors(batch)
        xy = batch["xy"].to(torch.float64)
        # the miner takes the positions on the CPU and may return its indices on any device: they index the
        # CPU positions on the CPU and the aerial descriptors on the module's device
        neg_idx = self.miner.mine(g.descriptor.detach(), xy.cpu())  # [B, K] training-frame indices
        uniq, inverse = torch.unique(neg_idx.cpu(), return_inverse=True)
        neg_tiles = self._train_tiles(uniq)
        grid_tiles, grid_xy = self._grid_negatives()  # extra contrastive negatives (data.grid_negatives)
        # positives, negatives (and grid tiles) in ONE aerial forward: separate passes would give BatchNorm
        # different batch statistics for each, a shortcut that tells them apart without looking at the place
        b, u = len(xy), len(uniq)
        parts = [batch["tiles"], neg_tiles] + ([grid_tiles] if grid_tiles is not None else [])
        aerial = self.aerial({m: torch.cat([p[m] for p in parts]) for m in batch["tiles"]})
        positive, negatives = aerial[:b], aerial[b:b + u][inverse.to(self.device)]  # [B, C], [B, K, C]
        neg_xy = self._train_xy[neg_idx.cpu()].to(xy.device)
        pool_xy = self._train_xy[uniq] if grid_xy is None else torch.cat([self._train_xy[uniq], grid_xy])
        pool_xy = pool_xy.to(xy.device)
        # the loss in float32 with autocast off (agplace.precision): the identity in a float32 run
        with autocast_off(self.device.type):
            # a positive cut off its query's centre (data.train_offset) sits at the query's position + offset
            pos_xy = xy + batch["offset"].to(xy) if "offset" in batch else None
            out = self.loss(float32_fields(LossBatch(g, xy, positive, negatives, neg_xy, pool=aerial[b:],
                                                     pool_xy=pool_xy, positive_xy=pos_xy)))
            if not isinstance(out, dict) or "loss" not in out:
                raise TypeError(f"loss {type(self.loss).__name__} returned {type(out).__name__}; a loss returns "
                                "{'loss': total, <term>: value, ...} (agplace.contract)")
            if camera_only is not None:
                term = self._camera_only_term(camera_only.descriptor, ~camera_dropped, xy, positive,
                                              xy if pos_xy is None else pos_xy, aerial[b:], pool_xy)
                if term is not None:
                    out["contrastive_camera"] = term
                    out["loss"] = out["loss"] + self.hparams.camera_only_weight * term
        for name, value in out.items():  # the total and whatever terms the loss returned
            self.log(f"train/{name}", value, prog_bar=name == "loss", batch_size=b)
        # what the diagnostics callback reads (agplace.diagnostics): the terms and the batch's descriptors
        return {"loss": out["loss"], "terms": {k: v.detach() for k, v in out.items() if k != "loss"},
                "ground": g.descriptor.detach(), "positive": positive.detach(), "negatives": negatives.detach()}

    @property
    def triplet_margin(self) -> float:
        """The triplet margin of the loss (0.1 when the loss has none), for the diagnostics."""
        return float(getattr(getattr(self.loss, "triplet", None), "margin", 0.1))

    # ------------------------------------------------------------------------------------------ validation
    # dataloader 0: ground queries of the split; dataloader 1: the aerial tiles of the same split's frames
    def _eval_step(self, batch: Batch, dataloader_idx: int, where: str = "validation_step") -> None:
        check_batch_device(batch, self.device, where)
        if dataloader_idx == 0:
            desc = self.ground_descriptors(batch).descriptor
        else:
            desc = self.aerial(batch["tiles"])
        self._val[dataloader_idx].append((batch["index"], desc.detach(), batch["xy"].to(torch.float64)))

    def _gathered(self, which: int) -> tuple[np.ndarray, np.ndarray]:
        """(descriptors [N, C], positions [N, 2]) over all ranks, one row per dataset index."""
        parts = self._val[which]
        if not parts:
            return np.zeros((0, 1), np.float32), np.zeros((0, 2))
        idx = torch.cat([p[0] for p in parts]).to(self.device)
        desc = torch.cat([p[1] for p in parts])
        xy = torch.cat([p[2] for p in parts]).to(self.device)
        if self.trainer.world_size > 1:
            idx, desc, xy = (self.all_gather(t).flatten(0, 1) for t in (idx, desc, xy))
        idx, desc, xy = idx.cpu().numpy(), desc.float().cpu().numpy(), xy.cpu().numpy()
        _, first = np.unique(idx, return_index=True)  # DistributedSampler pads with repeats
        order = first[np.argsort(idx[first])]
        return desc[order], xy[order]

    def _eval_end(self, prefix: str) -> None:
        q, q_xy = self._gathered(0)
        d, d_xy = self._gathered(1)
        self._val = {0: [], 1: []}
        self.last_eval = None
        if len(q) == 0 or len(d) == 0:
            return
        rec = recall_at_k(q, d, q_xy, d_xy, ks=tuple(self.hparams.ks), threshold=self.hparams.eval_threshold)
        self.last_eval = {"queries": q, "database": d, "query_xy": q_xy, "db_xy": d_xy,
                          "threshold": float(self.hparams.eval_threshold), "ks": tuple(self.hparams.ks),
                          "recall": {int(k): float(v) for k, v in rec.items()}}
        for k, v in rec.items():
            self.log(f"{prefix}/R@{k}", float(v), prog_bar=k == 1, sync_dist=False, rank_zero_only=False)

    def on_validation_epoch_start(self) -> None:
        self._val = {0: [], 1: []}

    def validation_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, dataloader_idx)

    def on_validation_epoch_end(self) -> None:
        self._eval_end("val")

    def on_test_epoch_start(self) -> None:
        self._val = {0: [], 1: []}

    def test_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, dataloader_idx, "test_step")

    def on_test_epoch_end(self) -> None:
        self._eval_end("test")

    def configure_callbacks(self):
        if not self.hparams.diagnostics:
            return []
        if any(isinstance(c, TrainingDiagnostics) for c in self.trainer.callbacks):
            return []
        return [TrainingDiagnostics()]

    # ------------------------------------------------------------------------------------------ optimiser
    def _voxel_parameters(self) -> list[nn.Parameter]:
        """The ground parameters trained at ``lr_voxel``: the voxel backbone's, and for a model that reads only
        the voxels (a LiDAR-only baseline) all of its parameters (its head is part of the LiDAR network)."""
        if self._ground_inputs == ("voxels",):
            return [p for p in self.ground.parameters() if p.requires_grad]
        backbone = getattr(self.ground, "voxel_backbone", None)
        return [p for p in backbone.parameters() if p.requires_grad] if backbone is not None else []

    def configure_optimizers(self):
        hp = self.hparams
        voxel = self._voxel_parameters()
        voxel_ids = {id(p) for p in voxel}
        image_fusion = [p for p in self.ground.parameters() if p.requires_grad and id(p) not in voxel_ids]
        groups = [{"params": image_fusion, "lr": hp.lr_image, "name": "image+fusion"},
                  {"params": voxel, "lr": hp.lr_voxel, "name": "voxel"},
                  {"params": [p for p in self.aerial.parameters() if p.requires_grad], "lr": hp.lr_aerial,
                   "name": "aerial"},
                  {"params": [p for p in self.loss.parameters() if p.requires_grad], "lr": hp.lr_image,
                   "name": "loss"}]
        groups = [g for g in groups if g["params"]]
        # the fused kernel updates every parameter in one pass: for 19 M parameters on a 2-core CPU the
        # per-tensor loop took 1.6 s an update and the fused kernel 0.08 s (micro-benchmark, machine loaded)
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point
                    for g in groups for p in g["params"])
        optimizer = torch.optim.Adam(groups, weight_decay=hp.weight_decay, fused=fused)
        if not hp.warmup_steps and not hp.cosine_schedule:
            return optimizer
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = min(hp.warmup_steps, total)

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            if not hp.cosine_schedule:
                return 1.0
            return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
