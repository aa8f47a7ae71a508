"""Grid pooling: the sparse per-cell average against a dense loop, its cell order against a north-up
tile's, the dense per-cell GeM, and the gridded fusion manifold / aerial encoder."""

from __future__ import annotations

import functools

import pytest
import torch
from torch import nn

from agplace.models.aerial import AerialEncoder
from agplace.models.fusion import FusionManifold
from agplace.models.pooling import gem2d, grid_gem2d
from agplace.sparse import SparseTensor, global_avg_pool, grid_avg_pool, grid_cells

pytestmark = pytest.mark.usefixtures("one_thread")


def random_voxels(seed: int = 0, batch: int = 3, channels: int = 4, stride: int = 1) -> SparseTensor:
    gen = torch.Generator().manual_seed(seed)
    rows = []
    for b in range(batch):
        xyz = torch.unique(torch.randint(-8, 8, (60, 3), generator=gen), dim=0)
        rows.append(torch.cat([torch.full((len(xyz), 1), b), xyz], 1))
    coords = torch.cat(rows)
    return SparseTensor(coords, torch.randn(len(coords), channels, generator=gen), batch_size=batch, stride=stride)


def test_grid_one_is_global_average():
    x = random_voxels()
    torch.testing.assert_close(grid_avg_pool(x, 1, 10.0), global_avg_pool(x))


@pytest.mark.parametrize("stride", [1, 2])
def test_grid_avg_pool_matches_a_loop_over_voxels(stride):
    x = random_voxels(seed=stride, stride=stride)
    grid, half = 3, 7.5  # input-voxel units; some voxels lie outside and go to the border cells
    out = grid_avg_pool(x, grid, half)
    assert out.shape == (x.batch_size, x.num_channels * grid * grid)
    expected = torch.zeros(x.batch_size, x.num_channels, grid, grid)
    counts = torch.zeros(x.batch_size, grid, grid)
    for (b, cx, cy, _), f in zip(x.coords.tolist(), x.feats):
        east = (cx * stride + stride / 2 + half) / (2 * half) * grid
        north = (cy * stride + stride / 2 + half) / (2 * half) * grid
        col = min(max(int(east // 1), 0), grid - 1)
        row = grid - 1 - min(max(int(north // 1), 0), grid - 1)
        expected[b, :, row, col] += f
        counts[b, row, col] += 1
    expected = expected / counts.clamp(min=1)[:, None]
    torch.testing.assert_close(out, expected.flatten(1))


def test_grid_cells_follow_a_north_up_image():
    # voxels north-east, south-west, south-east of the sensor (x east, y north) and one empty item
    coords = torch.tensor([[0, 5, 5, 0], [0, -6, -6, 0], [0, 5, -6, 0]])
    x = SparseTensor(coords, torch.ones(3, 1), batch_size=2)
    assert grid_cells(x, 2, 12.5).tolist() == [1, 2, 3]  # row-major from the north-west: NE=1, SW=2, SE=3
    out = grid_avg_pool(x, 2, 12.5).view(2, 1, 2, 2)
    assert out[0, 0].tolist() == [[0.0, 1.0], [1.0, 1.0]] and not out[1].any()
    # the dense side: a tile bright only in its north-east quarter fills the same cell
    tile = torch.zeros(1, 1, 8, 8)
    tile[:, :, :4, 4:] = 1.0
    dense = grid_gem2d(tile, 3.0, 2).view(2, 2)
    assert dense.argmax().item() == 1


def test_grid_gem2d_matches_gem2d_per_cell():
    x = torch.rand(2, 5, 8, 12)
    out = grid_gem2d(x, 3.0, 2).view(2, 5, 2, 2)
    torch.testing.assert_close(out[..., 0, 1], gem2d(x[:, :, :4, 6:], 3.0))
    torch.testing.assert_close(grid_gem2d(x, 3.0, 1), gem2d(x, 3.0))


def test_gridded_fusion_manifold_and_aerial_encoder():
    with pytest.raises(ValueError, match="grid_half_width"):
        FusionManifold((8, 16), (8, 16), grid=2)
    fm = FusionManifold((8, 16), (8, 16), dim=16, grid=2, grid_half_width=8.0, voxel_size=0.5)
    assert isinstance(fm.charts_3d[0], nn.Linear) and fm.charts_3d[0].in_features == 8 * 4
    maps_2d = [torch.randn(3, 8, 8, 8), torch.randn(3, 16, 4, 4)]
    maps_3d = [random_voxels(channels=8), random_voxels(seed=1, channels=16, stride=2)]
    e = fm(maps_2d, maps_3d)
    assert e.shape == (3, 16) and torch.isfinite(e).all()
    # moving one item's voxels to the other side of the sensor changes e_fuse only with the grid
    flipped = [SparseTensor(m.coords * torch.tensor([1, -1, -1, 1]), m.feats, batch_size=3, stride=m.stride)
               for m in maps_3d]
    assert not torch.allclose(fm(maps_2d, flipped), e)
    fm1 = FusionManifold((8, 16), (8, 16), dim=16)
    torch.testing.assert_close(fm1(maps_2d, flipped), fm1(maps_2d, maps_3d), atol=1e-5, rtol=1e-5)

    enc = AerialEncoder(layers=3, out_dim=32, grid=2)
    assert enc.mlp[0].in_features == 256 * 4
    d = enc(torch.randn(2, 3, 64, 64))
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))
    d.sum().backward()
    assert enc.pool.p.grad is not None and enc.pool.p.grad.abs() > 0


def test_module_refuses_a_grid_placed_at_another_voxel_size():
    from agplace.models import AerialModel, GroundModel, ImageBackbone, Stage2, VoxelBackbone
    from agplace.module import AGPlaceModule

    img, vox = ImageBackbone(), VoxelBackbone(planes=(8, 16, 24))
    fm = functools.partial(FusionManifold, grid=2, grid_half_width=12.5, voxel_size=0.5)
    ground = GroundModel(img, vox, fm, Stage2)
    aerial = AerialModel({"roadmap": AerialEncoder(out_dim=256)})
    with pytest.raises(ValueError, match="voxel_size 0.5 but the module voxelises at 1.0"):
        AGPlaceModule(ground, aerial, voxel_size=1.0)
    assert AGPlaceModule(ground, aerial, voxel_size=0.5).ground.fusion.grid == 2
