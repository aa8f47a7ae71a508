"""The camera-only training term (model.camera_only_weight): its checks at start, the term itself against
InfoNCE by hand, and a seeded training step that logs it and moves the image branch."""

from __future__ import annotations

import pytest
import torch

from agplace.losses import AGPlaceLoss, InfoNCELoss, MVMMLoss, TripletLoss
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
from agplace.sensor_dropout import camera_only_term

pytestmark = pytest.mark.usefixtures("one_thread")


def small_parts() -> tuple[GroundModel, AerialModel]:
    torch.manual_seed(0)
    img, vox = ImageBackbone(), VoxelBackbone(4, planes=(8, 16, 24))
    ground = GroundModel(img, vox, FusionManifold, Stage2, embedding_dim=64)
    return ground, AerialModel({"roadmap": AerialEncoder(out_dim=64)})


def nce_loss() -> AGPlaceLoss:
    return AGPlaceLoss(MVMMLoss(), TripletLoss(), contrastive=InfoNCELoss())


def test_camera_only_weight_is_checked_at_start():
    ground, aerial = small_parts()
    with pytest.raises(ValueError, match="contrastive"):
        AGPlaceModule(ground, aerial, AGPlaceLoss(MVMMLoss(), TripletLoss()), voxel_features=("ones", "position"),
                      camera_only_weight=1.0)
    with pytest.raises(ValueError, match=">= 0"):
        AGPlaceModule(ground, aerial, nce_loss(), voxel_features=("ones", "position"), camera_only_weight=-1.0)

    class NoViews(torch.nn.Module):  # a ground model of the contract without the camera-only pass
        out_channels = 64

        def forward(self, images, voxels):
            raise AssertionError("not called")

    with pytest.raises(ValueError, match="forward_with_camera_only"):
        AGPlaceModule(NoViews(), aerial, nce_loss(), voxel_features=("ones", "position"), camera_only_weight=1.0)


def test_camera_only_term_is_infonce_over_the_kept_queries():
    ground, aerial = small_parts()
    module = AGPlaceModule(ground, aerial, nce_loss(), voxel_features=("ones", "position"), camera_only_weight=1.0)
    gen = torch.Generator().manual_seed(0)
    b, u, c = 5, 3, 64
    camera, positive, pool = (torch.nn.functional.normalize(torch.randn(n, c, generator=gen), dim=1)
                              for n in (b, b, u))
    xy = torch.arange(b, dtype=torch.float64)[:, None] * torch.tensor([[100.0, 0.0]], dtype=torch.float64)
    pool_xy = torch.tensor([[0.0, 500.0], [0.0, 600.0], [50.0, 10.0]], dtype=torch.float64)
    every = camera_only_term(module.loss.contrastive, camera, torch.ones(b, dtype=torch.bool), xy, positive, xy, pool, pool_xy)
    torch.testing.assert_close(every, module.loss.contrastive(camera, xy, torch.cat([positive, pool]),
                                                              torch.cat([xy, pool_xy])))
    keep = torch.tensor([True, False, True, True, False])
    some = camera_only_term(module.loss.contrastive, camera, keep, xy, positive, xy, pool, pool_xy)
    order = torch.tensor([0, 2, 3, 1, 4])  # the kept queries' positives first, then the others, then the pool
    torch.testing.assert_close(some, module.loss.contrastive(camera[keep], xy[keep],
                                                             torch.cat([positive[order], pool]),
                                                             torch.cat([xy[order], pool_xy])))
    assert not torch.isclose(some, every)
    # positives cut off their queries' centres (data.train_offset) sit at their tiles' centres, as in the loss
    tile_xy = xy + torch.tensor([[80.0, 0.0]], dtype=torch.float64)  # 20 m from the next query: inside its band
    moved = camera_only_term(module.loss.contrastive, camera, keep, xy, positive, tile_xy, pool, pool_xy)
    torch.testing.assert_close(moved, module.loss.contrastive(camera[keep], xy[keep],
                                                              torch.cat([positive[order], pool]),
                                                              torch.cat([tile_xy[order], pool_xy])))
    assert not torch.isclose(moved, some)
    assert camera_only_term(module.loss.contrastive, camera, torch.zeros(b, dtype=torch.bool), xy, positive, xy,
                            pool, pool_xy) is None
