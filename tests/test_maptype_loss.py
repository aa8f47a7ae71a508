"""Each map type's own descriptor trained as a database (model.maptype_weight): a training step computes the
loss again with each map type's descriptors in the fused ones' place, and adds their mean at the weight."""

from __future__ import annotations

import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from agplace.data import AGDataModule
from agplace.losses import AGPlaceLoss, MVMMLoss, TripletLoss
from agplace.mining import HardNegativeMining
from agplace.models import (
    AerialEncoder,
    AerialModel,
    FusionManifold,
    GroundModel,
    ImageBackbone,
    Stage2,
    VoxelBackbone,
)
from agplace.module import AGPlaceModule


class _SpyLoss(AGPlaceLoss):
    """AGPlaceLoss that keeps each call's positives and total."""

    def __init__(self) -> None:
        super().__init__(MVMMLoss(), TripletLoss())
        self.positives: list[torch.Tensor] = []
        self.totals: list[float] = []

    def forward(self, batch):
        out = super().forward(batch)
        self.positives.append(batch.positive.detach().clone())
        self.totals.append(float(out["loss"].detach()))
        return out


def _module(loss, weight, maptypes=("satellite", "roadmap"), symmetry=None):
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)), FusionManifold, Stage2,
                         embedding_dim=64)
    aerial = AerialModel({m: AerialEncoder(out_dim=64) for m in maptypes})
    return AGPlaceModule(ground, aerial, loss, HardNegativeMining(n_candidates=12, refresh_every=8, n_negatives=2),
                         voxel_size=1.0, voxel_features=("ones", "position"), maptype_weight=weight,
                         symmetry_consistency=symmetry, diagnostics=False)


def _datamodule(ag, maptypes=("satellite", "roadmap")):
    return AGDataModule(str(ag), maptypes=list(maptypes), image_short_side=32, tile_crop=256, tile_resize=32,
                        batch_size=4, num_workers=0, val_ratio=0.3, north_up=True, crop_to_tile=True,
                        grid_downsample=1.0, cache_tiles=True, augment_symmetry=True, check_files=False,
                        camera_view="bev", camera_height=1.65)


class _Logged(pl.Callback):
    def __init__(self) -> None:
        self.steps: list[dict] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        self.steps.append({"loss": float(outputs["loss"]), **{k: float(v) for k, v in outputs["terms"].items()}})


def _fit(module, dm, *callbacks):
    pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, num_sanity_val_steps=0,
               enable_progress_bar=False, enable_model_summary=False, max_steps=2, limit_val_batches=0,
               callbacks=list(callbacks)).fit(module, dm)


def test_each_map_type_stands_in_for_the_fused_descriptor_and_the_total_adds_their_mean(ag_tiny):
    pl.seed_everything(3)
    loss, logged = _SpyLoss(), _Logged()
    _fit(_module(loss, 0.5), _datamodule(ag_tiny), logged)
    assert len(loss.positives) == 6  # two steps: the fused descriptors, then satellite's, then road map's
    for step, k in zip(logged.steps, range(0, 6, 3)):
        fused, sat, road = loss.positives[k:k + 3]
        # the fused positives are the normalised mean of the two map types' (AerialModel's "mean" fusion)
        assert torch.allclose(F.normalize((sat + road) / 2, dim=-1), fused, atol=1e-5)
        assert not torch.allclose(sat, road, atol=1e-3)
        total_fused, total_sat, total_road = loss.totals[k:k + 3]
        assert step["maptype_satellite"] == pytest.approx(total_sat, rel=1e-5)
        assert step["maptype_roadmap"] == pytest.approx(total_road, rel=1e-5)
        assert step["loss"] == pytest.approx(total_fused + 0.5 * (total_sat + total_road) / 2, rel=1e-5)


def test_with_the_second_symmetry_each_map_type_is_trained_in_both(ag_tiny):
    pl.seed_everything(4)
    loss, logged = _SpyLoss(), _Logged()
    _fit(_module(loss, 1.0, symmetry=0.0), _datamodule(ag_tiny), logged)
    assert len(loss.positives) == 12  # two steps x (fused, satellite, road map) x two symmetries
    for step, k in zip(logged.steps, range(0, 12, 6)):
        t = loss.totals[k:k + 6]
        assert step["maptype_satellite"] == pytest.approx(0.5 * (t[2] + t[3]), rel=1e-5)
        assert step["maptype_roadmap"] == pytest.approx(0.5 * (t[4] + t[5]), rel=1e-5)


def test_off_at_weight_zero_and_with_one_map_type(ag_tiny):
    for weight, maptypes in ((0.0, ("satellite", "roadmap")), (1.0, ("satellite",))):
        pl.seed_everything(5)
        loss, logged = _SpyLoss(), _Logged()
        _fit(_module(loss, weight, maptypes), _datamodule(ag_tiny, maptypes), logged)
        assert len(loss.positives) == 2  # one loss call a step
        assert not any(k.startswith("maptype_") for step in logged.steps for k in step)


def test_a_negative_weight_is_refused():
    with pytest.raises(ValueError, match="maptype_weight must be >= 0"):
        _module(_SpyLoss(), -0.5)
