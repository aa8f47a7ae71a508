"""The second symmetry of a training step (model.symmetry_consistency, agplace.symmetry_pair): the term's
value against a hand computation and its properties, the batch turned alike, and a training step that trains
both symmetries and logs their agreement."""

from __future__ import annotations

import math

import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from agplace.contract import GroundOutput
from agplace.data import AGDataModule
from agplace.data.datasets import dihedral_points, dihedral_tile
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
from agplace.symmetry_pair import consistency, split_ground, turn_batch


def _unit(*shape, seed=0):
    return F.normalize(torch.randn(*shape, generator=torch.Generator().manual_seed(seed)), dim=-1)


def test_the_term_is_the_symmetric_kl_of_the_two_softmaxes():
    ga, gb, ta, tb = _unit(3, 8, seed=1), _unit(3, 8, seed=2), _unit(5, 8, seed=3), _unit(5, 8, seed=4)
    pa, pb = torch.softmax(ga @ ta.T / 0.1, 1), torch.softmax(gb @ tb.T / 0.1, 1)
    kl = lambda p, q: float((p * (p / q).log()).sum(1).mean())  # noqa: E731
    want = 0.5 * (kl(pa, pb) + kl(pb, pa))
    assert consistency(ga, ta, gb, tb, 0.1).item() == pytest.approx(want, rel=1e-5)
    assert consistency(gb, tb, ga, ta, 0.1).item() == pytest.approx(want, rel=1e-5)  # symmetric
    assert consistency(ga, ta, ga, ta).item() == pytest.approx(0.0, abs=1e-7)
    # the same scores with the tiles listed in another order are no longer the same ranking
    assert consistency(ga, ta, ga, ta.flip(0)).item() > 0.01
    with pytest.raises(ValueError, match="differ in shape"):
        consistency(ga, ta, ga, ta[:4])


def test_the_term_weighs_the_top_of_the_ranking_more_at_a_lower_temperature():
    g, t = _unit(4, 16, seed=5), _unit(6, 16, seed=6)
    other = _unit(4, 16, seed=7)
    assert consistency(g, t, other, t, 0.05).item() > consistency(g, t, other, t, 1.0).item()


def test_turn_batch_turns_cloud_image_and_tiles_alike():
    tiles = {"satellite": torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)}
    batch = {"images": torch.rand(2, 3, 4, 4), "points": [torch.rand(5, 4), torch.rand(3, 4)], "tiles": tiles}
    for k in range(1, 8):
        images, points, turned = turn_batch(batch, k, bird_eye=True)
        assert torch.equal(images, dihedral_tile(batch["images"], k))  # a bird's-eye raster turns as a tile
        assert all(torch.equal(p, dihedral_points(q, k)) for p, q in zip(points, batch["points"]))
        assert torch.equal(turned["satellite"], dihedral_tile(tiles["satellite"], k))
    images, _, _ = turn_batch(batch, 4, bird_eye=False)  # a perspective image is mirrored only
    assert torch.equal(images, batch["images"].flip(-1))
    images, _, _ = turn_batch(batch, 1, bird_eye=False)
    assert torch.equal(images, batch["images"])


def test_split_ground_keeps_missing_embeddings_missing():
    out = GroundOutput(torch.arange(8.0).reshape(4, 2), None, torch.arange(8.0).reshape(4, 2) + 10)
    a, b = split_ground(out, 2)
    assert a.descriptor.tolist() == [[0, 1], [2, 3]] and b.descriptor.tolist() == [[4, 5], [6, 7]]
    assert a.emb_2d is None and b.emb_fuse is None and b.emb_3d.tolist() == [[14, 15], [16, 17]]


class _SpyLoss(AGPlaceLoss):
    """AGPlaceLoss that keeps the positives each call was given."""

    def __init__(self) -> None:
        super().__init__(MVMMLoss(), TripletLoss())
        self.positives: list[torch.Tensor] = []

    def forward(self, batch):
        self.positives.append(batch.positive.detach().clone())
        return super().forward(batch)


def _module(loss, weight):
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)), FusionManifold, Stage2,
                         embedding_dim=64)
    aerial = AerialModel({"satellite": AerialEncoder(out_dim=64), "roadmap": AerialEncoder(out_dim=64)})
    return AGPlaceModule(ground, aerial, loss, HardNegativeMining(n_candidates=12, refresh_every=8, n_negatives=2),
                         voxel_size=1.0, voxel_features=("ones", "position"), symmetry_consistency=weight,
                         diagnostics=False)


def _datamodule(ag, north_up=True):
    return AGDataModule(str(ag), image_short_side=32, tile_crop=256, tile_resize=32, batch_size=4, num_workers=0,
                        val_ratio=0.3, north_up=north_up, crop_to_tile=north_up, grid_downsample=1.0,
                        cache_tiles=True, augment_symmetry=north_up, check_files=False, camera_view="bev",
                        camera_height=1.65)


class _Logged(pl.Callback):
    def __init__(self) -> None:
        self.terms: list[dict] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        self.terms.append({k: float(v) for k, v in outputs["terms"].items()})


def _trainer(*callbacks):
    return pl.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, num_sanity_val_steps=0,
                      enable_progress_bar=False, enable_model_summary=False, max_steps=2, limit_val_batches=0,
                      callbacks=list(callbacks))


def test_a_step_trains_both_symmetries_and_logs_their_agreement(ag_tiny):
    pl.seed_everything(3)
    loss, logged = _SpyLoss(), _Logged()
    module = _module(loss, 0.5)
    _trainer(logged).fit(module, _datamodule(ag_tiny))
    assert len(loss.positives) == 4  # two steps, each symmetry's loss once
    for first, second in zip(loss.positives[::2], loss.positives[1::2]):
        assert first.shape == second.shape and not torch.allclose(first, second)  # the tiles were turned
    for terms in logged.terms:
        assert math.isfinite(terms["symmetry_consistency"]) and terms["symmetry_consistency"] > 0


def test_it_needs_north_up_clouds_and_a_weight_of_at_least_zero(ag_tiny):
    with pytest.raises(ValueError, match="symmetry_consistency must be None"):
        _module(_SpyLoss(), -1.0)
    with pytest.raises(ValueError, match="needs north-up clouds"):
        _trainer().fit(_module(_SpyLoss(), 1.0), _datamodule(ag_tiny, north_up=False))
