"""The MinkFPN-style voxel backbone: contract, empty items, order invariance, gradients."""

from __future__ import annotations

import pytest
import torch

from agplace.models import VoxelBackbone, VoxelBackboneOutput
from agplace.sparse import BasicBlock, voxelize

pytestmark = pytest.mark.usefixtures("one_thread")


SMALL = {"planes": (8, 16, 32), "layers": (1, 1, 1)}


def scene(seed: int, n: int = 3000) -> torch.Tensor:
    """A ground plane, a wall and a blob: float32 [n, 4] (x, y, z, reflectance), metres."""
    gen = torch.Generator().manual_seed(seed)
    k = n // 3
    ground = torch.cat([torch.rand(k, 2, generator=gen) * 30 - 15, torch.full((k, 1), -1.7)], 1)
    wall = torch.cat(
        [torch.full((k, 1), 6.0), torch.rand(k, 2, generator=gen) * torch.tensor([20.0, 5.0])], 1
    )
    blob = torch.randn(n - 2 * k, 3, generator=gen) * 1.5 + torch.tensor([-4.0, 3.0, 0.0])
    xyz = torch.cat([ground, wall, blob]) + 0.02 * torch.randn(n, 3, generator=gen)
    return torch.cat([xyz, torch.rand(n, 1, generator=gen)], 1)


def test_contract_and_level_shapes():
    net = VoxelBackbone(in_channels=1, **SMALL)
    assert net.level_channels == (8, 16, 32) and net.out_channels == 32
    x = voxelize([scene(0), scene(1)], 0.5)
    out = net(x)
    assert isinstance(out, VoxelBackboneOutput)
    assert [lv.num_channels for lv in out.levels] == [8, 16, 32]
    assert [lv.stride for lv in out.levels] == [2, 4, 8]
    assert out.final is out.levels[-1] and out.global_desc.shape == (2, 32)
    assert all(lv.manager is x.manager for lv in out.levels)
    assert len(out.levels[0]) > len(out.levels[1]) > len(out.levels[2]) > 0


def test_default_widths_are_agplace():
    net = VoxelBackbone()
    assert net.level_channels == (64, 128, 256) and net.out_channels == 256
    assert net.conv0.kernel_size == 5 and not net.top_down
    assert [d.kernel_size for d in net.down] == [2, 2, 2] and [d.stride for d in net.down] == [2, 2, 2]


def test_top_down_path():
    net = VoxelBackbone(**SMALL, top_down=True, lateral_dim=12)
    out = net(voxelize([scene(0)], 0.5))
    assert net.out_channels == 12 and out.final.num_channels == 12
    assert out.final.same_coords(out.levels[1]) and out.global_desc.shape == (1, 12)
    net2 = VoxelBackbone(**SMALL, top_down=True, top_down_levels=2)
    out2 = net2(voxelize([scene(0)], 0.5))
    assert out2.final.same_coords(out2.levels[0]) and out2.final.stride == 2 and out2.final.num_channels == 32
    with pytest.raises(ValueError, match="top_down_levels"):
        VoxelBackbone(**SMALL, top_down=True, top_down_levels=3)


@pytest.mark.parametrize("train", [True, False])
def test_shuffled_cloud_gives_identical_descriptors(train):
    torch.manual_seed(0)
    net = VoxelBackbone(in_channels=5, **SMALL).train(train)  # ones + reflectance + 3 offsets
    cloud = scene(2)
    perm = torch.randperm(cloud.shape[0])
    feats = ("ones", "reflectance", "offset")
    a = net(voxelize([cloud, scene(3)], 0.5, features=feats)).global_desc
    b = net(voxelize([cloud[perm], scene(3)], 0.5, features=feats)).global_desc
    assert torch.equal(a, b)


def test_empty_item_gives_zero_descriptor_and_leaves_the_others_alone():
    torch.manual_seed(0)
    net = VoxelBackbone(**SMALL).eval()
    with_empty = net(voxelize([scene(4), torch.zeros(0, 4), scene(5)], 0.5))
    without = net(voxelize([scene(4), scene(5)], 0.5))
    g = with_empty.global_desc
    assert float(g[1].detach().abs().sum()) == 0.0
    torch.testing.assert_close(g[[0, 2]], without.global_desc)
    assert with_empty.levels[0].counts()[1] == 0


def test_all_empty_batch_and_training_gradients():
    net = VoxelBackbone(**SMALL)
    nothing = net(voxelize([torch.full((5, 3), float("nan")), torch.zeros(0, 3)], 0.5))
    assert torch.equal(nothing.global_desc, torch.zeros(2, 32))
    out = net(voxelize([scene(6), torch.zeros(0, 4), scene(7)], 0.5))
    (out.global_desc.sum() + sum(lv.feats.mean() for lv in out.levels)).backward()
    grads = [p.grad for p in net.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert float(net.conv0.weight.grad.abs().sum()) > 0 and float(net.pool.p.grad.abs()) > 0


def test_basic_block_variant_and_input_check():
    net = VoxelBackbone(in_channels=2, **SMALL, block=BasicBlock)
    assert not any(hasattr(b, "eca") for blocks in net.blocks for b in blocks)
    with pytest.raises(ValueError, match="expects 2 input channels"):
        net(voxelize([scene(0)], 0.5))
