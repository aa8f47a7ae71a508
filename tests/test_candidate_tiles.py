"""Mined negatives' tiles come from the loader workers (agplace.data.candidate_tiles), not the training
step: same tensors, same symmetry draws, the same run number for number, and no tile decoded in the
main process during fit."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch

import agplace.module as module_mod
from agplace.data import AGDataModule
from agplace.data.candidate_tiles import CandidateTiles
from agplace.data.datasets import TileDataset
from agplace.digest import state_digest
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


def _datamodule(ag: Path, workers: int) -> AGDataModule:
    # no tile cache: every negative is decoded from its PNG, the real-data path
    return AGDataModule(str(ag), image_short_side=48, tile_crop=256, tile_resize=64, batch_size=8,
                        eval_batch_size=32, num_workers=workers, val_ratio=0.3, north_up=True, crop_to_tile=True,
                        grid_downsample=1.0, cache_tiles=False, augment_symmetry=True)


def _module() -> AGPlaceModule:
    torch.manual_seed(3)
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)),
                         FusionManifold, Stage2, embedding_dim=64)
    aerial = AerialModel({"satellite": AerialEncoder(out_dim=64), "roadmap": AerialEncoder(out_dim=64)})
    # 40 candidates refreshed every 24 queries (3 steps of 8): a refresh in the middle of the run; 3 near
    # negatives per query: tiles that are not candidates, loaded on demand
    miner = HardNegativeMining(n_candidates=40, refresh_every=24, n_negatives=2, n_near=3)
    return AGPlaceModule(ground, aerial, AGPlaceLoss(MVMMLoss(), TripletLoss()), miner, voxel_size=1.0,
                         voxel_features=("ones", "position"), lr_image=3e-4, lr_aerial=3e-4, lr_voxel=1e-3,
                         sensor_dropout=0.2)


def _fit(ag: Path, workers: int) -> tuple[str, AGPlaceModule]:
    pl.seed_everything(11)
    module = _module()
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, num_sanity_val_steps=0,
                         enable_progress_bar=False, enable_model_summary=False, max_steps=7, limit_val_batches=0)
    trainer.fit(module, _datamodule(ag, workers))
    return state_digest(module), module


@pytest.fixture
def main_process_loads(monkeypatch):
    """The indices TileDataset.tiles loaded in THIS process (forked workers append to their own copy)."""
    calls: list[int] = []
    original = TileDataset.tiles
    pid = os.getpid()

    def spy(self, i, symmetry=None):
        if os.getpid() == pid:
            calls.append(int(i))
        return original(self, i, symmetry)

    monkeypatch.setattr(TileDataset, "tiles", spy)
    return calls


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_same_run_and_no_tile_loaded_in_the_main_process(ag_tiny, main_process_loads, monkeypatch):
    new_digest, module = _fit(ag_tiny, workers=2)
    assert main_process_loads == [], "a tile was decoded in the training process"
    assert module._candidates is None  # closed at the end of fit
    assert module.miner.n_refreshes == 3  # steps 0, 3 and 6

    # the loading as it was: every negative read by TileDataset.tiles in the training step
    monkeypatch.setattr(module_mod, "CandidateTiles", lambda *a, **k: None)
    old_digest, old = _fit(ag_tiny, workers=2)
    assert len(main_process_loads) > 7 * 8  # each step's negatives, and the candidates at each refresh
    assert old_digest == new_digest
    assert torch.equal(old.miner.candidate_indices, module.miner.candidate_indices)


def test_candidate_tiles_match_the_dataset(ag_tiny):
    dm = _datamodule(ag_tiny, workers=0)
    dm.setup("fit")
    ds = dm.train_tiles
    pool = CandidateTiles(ds, num_workers=2, batch_size=3)
    try:
        pool.retain([5, 1, 9, 2])
        assert len(pool) == 4 and pool.passes == 1 and pool.loaded == 4
        pool.retain([2, 7])  # 2 is kept, 7 loaded, the others dropped
        assert len(pool) == 2 and 5 not in pool and pool.loaded == 5
        idx = torch.tensor([7, 2, 2, 4])  # 4 is not held: loaded on demand
        torch.manual_seed(0)
        got = pool.get(idx)
        torch.manual_seed(0)
        items = [ds.tiles(int(i)) for i in idx]
        want = {m: torch.stack([it[m] for it in items]) for m in ds.maptypes}
        assert set(got) == set(want) == {"satellite", "roadmap"}
        for m in want:
            assert got[m].shape == (4, 3, 64, 64) and torch.equal(got[m], want[m])
        # the draws were the same ones: the global RNG is where the dataset's own draws leave it
        torch.manual_seed(0)
        pool.get(idx)
        after_pool = torch.rand(1)
        torch.manual_seed(0)
        [ds.tiles(int(i)) for i in idx]
        assert torch.equal(after_pool, torch.rand(1))
    finally:
        pool.close()
    assert len(pool) == 0


def test_negative_workers_rejected():
    with pytest.raises(ValueError, match="num_workers"):
        CandidateTiles(None, num_workers=-1)  # type: ignore[arg-type]
