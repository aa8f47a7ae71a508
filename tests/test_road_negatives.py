"""The town's road places in the hard-negative miner's database (data.road_negatives): which places, away
from every validation and test frame, their tiles behind the training frames', and a fit that mines from
them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
from conftest import build_ag

from agplace.data import AGDataModule, DatasetError, TileDataset
from agplace.data.datasets import dihedral_tile
from agplace.data.manifest import load_grid
from agplace.data.road_grid import road_grid
from agplace.data.road_negatives import MinedTiles, road_negative_points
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


@pytest.fixture(scope="module")
def ag_roads(synthtown_tiny: Path, tmp_path_factory) -> Path:
    """synthtown tiny's aerial-ground dataset with 512 px tiles and a 12.5 m grid: a 256 px crop may move
    anywhere in a grid cell, as a road grid needs."""
    return build_ag(synthtown_tiny, tmp_path_factory.mktemp("ag") / "tiny512", size=512, grid_stride=12.5)


def _datamodule(ag: Path, **kw) -> AGDataModule:
    return AGDataModule(str(ag), image_short_side=48, tile_crop=256, tile_resize=32, batch_size=4, num_workers=0,
                        val_ratio=0.3, north_up=True, crop_to_tile=True, grid_downsample=1.0, cache_tiles=True,
                        augment_symmetry=True, check_files=False, **kw)


def _min_distance(xy: np.ndarray, frames: list) -> np.ndarray:
    held = np.array([f.xy for f in frames], np.float64)
    return np.sqrt(((xy[:, None] - held[None]) ** 2).sum(-1)).min(1)


def test_road_places_are_the_road_grid_away_from_validation_and_test(ag_roads):
    dm = _datamodule(ag_roads)
    dm.setup("fit")
    held = dm.frames["val"] + dm.frames["test"]
    places = road_negative_points(dm.dataset, ["satellite"], 256, 5.0, held, 25.0)
    meta = dm.dataset.meta
    every = road_grid(load_grid(dm.dataset, ["satellite", "roadmap"]), 12.5, float(meta["metres_per_pixel"]),
                      512, 256, spacing_m=5.0)
    far = [p for p in every if _min_distance(np.array([p.xy]), held)[0] > 25.0]
    assert 0 < len(places) == len(far) < len(every)  # some road places are near a judged frame
    assert [(p.id, p.xy, p.shift) for p in places] == [(p.id, p.xy, p.shift) for p in far]
    assert all(sorted(p.tiles) == ["satellite"] for p in places)  # the road map was only read to find roads
    assert (_min_distance(np.array([p.xy for p in places]), held) > 25.0).all()
    assert any(p.shift != (0, 0) for p in places)  # moved onto the road, off the lattice points


def test_road_places_errors_name_meta_json(ag_roads, ag_tiny):
    dm = _datamodule(ag_roads)
    dm.setup("fit")
    held = dm.frames["val"] + dm.frames["test"]
    with pytest.raises(DatasetError, match=r"meta.json: data.road_negatives: .*spacing in \(0, 12.5\] m"):
        road_negative_points(dm.dataset, ["satellite", "roadmap"], 256, 20.0, held, 25.0)
    with pytest.raises(DatasetError, match="meta.json: data.road_negatives: none of the .* farther than 10000 m"):
        road_negative_points(dm.dataset, ["satellite", "roadmap"], 256, 5.0, held, 10_000.0)
    small = _datamodule(ag_tiny)  # 320 px tiles: a 256 px crop cannot reach a 25 m cell's corners
    small.setup("fit")
    with pytest.raises(DatasetError, match="meta.json: data.road_negatives: .*build tiles of at least"):
        road_negative_points(small.dataset, ["satellite", "roadmap"], 256, 5.0, [], 25.0)
    with pytest.raises(ValueError, match="data.road_negatives is a spacing"):
        _datamodule(ag_roads, road_negatives=0.0)


def test_the_miner_database_is_the_frames_then_the_road_places(ag_roads):
    plain = _datamodule(ag_roads)
    plain.setup("fit")
    assert plain.mined_tiles is plain.train_tiles and plain.mined_xy is plain.train_xy
    dm = _datamodule(ag_roads, road_negatives=5.0)
    with pytest.raises(RuntimeError, match="not set up"):
        _ = dm.mined_xy
    dm.setup("fit")
    n = len(dm.train_xy)
    places = road_negative_points(dm.dataset, dm.maptypes, 256, 5.0, dm.frames["val"] + dm.frames["test"], 25.0)
    assert len(dm.mined_tiles) == len(dm.mined_xy) == n + len(places)
    np.testing.assert_array_equal(dm.mined_xy[:n], dm.train_xy)
    np.testing.assert_array_equal(dm.mined_xy[n:], np.array([p.xy for p in places]))
    own = TileDataset(places, dm.maptypes, dm.tile_tf)
    for i in (0, n - 1):
        assert torch.equal(dm.mined_tiles.tiles(i, symmetry=0)["roadmap"], dm.train_tiles.tiles(i, symmetry=0)["roadmap"])
    got = dm.mined_tiles.tiles(n + 2, symmetry=3)["satellite"]
    assert torch.equal(got, dihedral_tile(own.tiles(2)["satellite"], 3))
    assert not torch.equal(got, dm.mined_tiles.tiles(2, symmetry=3)["satellite"])
    with pytest.raises(IndexError, match="mined tile"):
        dm.mined_tiles.tiles(len(dm.mined_tiles))
    with pytest.raises(ValueError, match="map types"):
        MinedTiles(dm.train_tiles, TileDataset(places, ["satellite"], dm.tile_tf))


class _SpyMining(HardNegativeMining):
    """HardNegativeMining whose miner keeps the indices it mines (into the miner's database)."""

    def build(self, db_xy, embed, rank: int = 0):
        miner = super().build(db_xy, embed, rank=rank)
        self.mined, mine = [], miner.mine

        def spy(*args, **kwargs):
            idx = mine(*args, **kwargs)
            self.mined.append(idx.detach().cpu().clone())
            return idx

        miner.mine = spy
        return miner


def test_a_fit_mines_among_the_road_places(ag_roads):
    pl.seed_everything(3)
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)), FusionManifold, Stage2,
                         embedding_dim=64)
    aerial = AerialModel({"satellite": AerialEncoder(out_dim=64), "roadmap": AerialEncoder(out_dim=64)})
    loss = AGPlaceLoss(MVMMLoss(), TripletLoss())
    dm = _datamodule(ag_roads, road_negatives=5.0)
    dm.setup("fit")
    n, m = len(dm.train_xy), len(dm.mined_xy)
    # every item of the database is a candidate, and 6 negatives per query: the road places get mined
    mining = _SpyMining(n_candidates=m, refresh_every=1000, n_negatives=6)
    module = AGPlaceModule(ground, aerial, loss, mining, voxel_size=1.0, voxel_features=("ones", "position"))
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, num_sanity_val_steps=0,
                         enable_progress_bar=False, enable_model_summary=False, max_steps=2, limit_val_batches=0)
    trainer.fit(module, dm)
    assert len(module.miner.db_xy) == m and len(module._train_xy) == m
    mined = torch.cat(mining.mined).reshape(-1)
    assert len(mining.mined) == 2 and bool((mined >= 0).all()) and bool((mined < m).all())
    assert bool((mined >= n).any())  # road places among the negatives
    # a road place's tile goes to the aerial encoder as the frames' do (turned by the step's symmetry draw)
    tile = module._train_tiles(torch.tensor([n]))["roadmap"][0]
    plain = dm.mined_tiles.tiles(n, symmetry=0)["roadmap"]
    assert any(torch.equal(tile, dihedral_tile(plain, k)) for k in range(8))
