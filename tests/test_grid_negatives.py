"""Grid-database tiles as extra contrastive negatives (data.grid_negatives): which grid points a run may use,
and that the training step hands them to the loss with their positions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import pytorch_lightning as pl
import torch

from agplace.data import AGDataModule, DatasetError
from agplace.data.manifest import GridTile, grid_negative_points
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


@dataclass
class _At:
    xy: tuple[float, float]


def test_grid_points_near_held_out_frames_are_left_out():
    grid = [GridTile(str(i), (float(x), float(y)), {}) for i, (x, y) in
            enumerate([(0, 0), (30, 0), (24.9, 0), (100, 100), (0, 60)])]
    kept = grid_negative_points(grid, [_At((0.0, 0.0)), _At((0.0, 80.0))], 25.0)
    assert [g.id for g in kept] == ["1", "3"]  # (0, 0) and 24.9 m are near the first frame, (0, 60) 20 m from the second
    assert grid_negative_points(grid, [], 25.0) == grid
    assert grid_negative_points([], [_At((0.0, 0.0))], 25.0) == []


def _datamodule(ag: Path, n: int, **kw) -> AGDataModule:
    return AGDataModule(str(ag), image_short_side=48, tile_crop=256, tile_resize=32, batch_size=4, num_workers=0,
                        val_ratio=0.3, north_up=True, crop_to_tile=True, grid_downsample=1.0, cache_tiles=True,
                        augment_symmetry=True, check_files=False, grid_negatives=n, **kw)


def test_the_datamodule_keeps_grid_tiles_away_from_validation_and_test(ag_tiny):
    dm = _datamodule(ag_tiny, 3)
    dm.setup("fit")
    held = np.array([f.xy for f in dm.frames["val"] + dm.frames["test"]])
    d = np.sqrt(((dm.grid_xy[:, None] - held[None]) ** 2).sum(-1)).min(1)
    assert len(dm.grid_xy) >= 3 and (d > 25.0).all()
    tiles = dm.grid_tiles.tiles(0)
    assert sorted(tiles) == ["roadmap", "satellite"] and tiles["roadmap"].shape == (3, 32, 32)
    plain = _datamodule(ag_tiny, 0)
    plain.setup("fit")
    assert plain.grid_tiles is None
    with pytest.raises(DatasetError, match="meta.json: .* grid points lie farther than 25 m"):
        _datamodule(ag_tiny, 100_000).setup("fit")
    with pytest.raises(ValueError, match="grid_negatives"):
        _datamodule(ag_tiny, -1)


class _SpyLoss(AGPlaceLoss):
    """AGPlaceLoss that keeps what each training step gave it."""

    def __init__(self) -> None:
        super().__init__(MVMMLoss(), TripletLoss())
        self.seen: list[tuple[int, int, torch.Tensor]] = []

    def forward(self, batch):
        self.seen.append((batch.negatives.shape[0] * batch.negatives.shape[1], batch.pool.shape[0],
                          batch.pool_xy.detach().clone()))
        return super().forward(batch)


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_the_training_step_gives_the_loss_the_grid_tiles_with_their_positions(ag_tiny):
    pl.seed_everything(5)
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)),
                         FusionManifold, Stage2, embedding_dim=64)
    aerial = AerialModel({"satellite": AerialEncoder(out_dim=64), "roadmap": AerialEncoder(out_dim=64)})
    loss = _SpyLoss()
    module = AGPlaceModule(ground, aerial, loss, HardNegativeMining(n_candidates=20, refresh_every=8, n_negatives=2),
                           voxel_size=1.0, voxel_features=("ones", "position"))
    dm = _datamodule(ag_tiny, 5)
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, num_sanity_val_steps=0,
                         enable_progress_bar=False, enable_model_summary=False, max_steps=3, limit_val_batches=0)
    trainer.fit(module, dm)
    assert len(loss.seen) == 3
    grid_xy = torch.as_tensor(dm.grid_xy)
    train_xy = torch.as_tensor(dm.train_xy)
    for _, pool, pool_xy in loss.seen:
        tail = pool_xy[-5:]  # the grid tiles come after the mined negatives' unique tiles
        assert all(bool(((grid_xy - p).abs().sum(1) < 1e-9).any()) for p in tail)
        head = pool_xy[:-5]
        assert pool == len(head) + 5 and all(bool(((train_xy - p).abs().sum(1) < 1e-9).any()) for p in head)
