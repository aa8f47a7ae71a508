"""Feature-wise layers, pooling, broadcasts, ECA and residual blocks against per-item loops / dense grids."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from agplace.sparse import (
    BasicBlock,
    ECABasicBlock,
    ECALayer,
    GeM,
    SparseBatchNorm,
    SparseLinear,
    SparseReLU,
    SparseTensor,
    broadcast_add,
    broadcast_mul,
    eca_kernel_size,
    global_avg_pool,
    global_max_pool,
    global_sum_pool,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def make_batch(
    seed: int = 0, channels: int = 5, empty: tuple[int, ...] = (2,), batch: int = 4
) -> SparseTensor:
    gen = torch.Generator().manual_seed(seed)
    rows = []
    for b in range(batch):
        if b in empty:
            continue
        xyz = torch.unique(torch.randint(-6, 6, (40, 3), generator=gen), dim=0)
        rows.append(torch.cat([torch.full((xyz.shape[0], 1), b), xyz], 1))
    coords = torch.cat(rows)
    coords = coords[torch.randperm(coords.shape[0], generator=gen)]
    return SparseTensor(coords, torch.randn(coords.shape[0], channels, generator=gen), batch_size=batch)


def per_item(x: SparseTensor, fn) -> torch.Tensor:
    out = []
    for b in range(x.batch_size):
        f = x.feats[x.batch_index == b]
        out.append(fn(f) if f.shape[0] else torch.zeros(x.num_channels))
    return torch.stack(out)


def test_pooling_matches_per_item_loops():
    x = make_batch()
    torch.testing.assert_close(global_sum_pool(x), per_item(x, lambda f: f.sum(0)))
    torch.testing.assert_close(global_avg_pool(x), per_item(x, lambda f: f.mean(0)))
    torch.testing.assert_close(global_max_pool(x), per_item(x, lambda f: f.max(0).values))
    gem = GeM(p=2.5)
    ref = per_item(x, lambda f: f.clamp(min=1e-6).pow(2.5).mean(0).pow(1 / 2.5))
    torch.testing.assert_close(gem(x), ref)
    assert float(gem(x).detach()[2].abs().sum()) == 0.0  # the empty item pools to zeros


def test_pooling_gradients_are_finite_with_an_empty_item():
    x = make_batch()
    feats = x.feats.clone().requires_grad_(True)
    x = x.replace_feats(feats)
    gem = GeM()
    (gem(x).sum() + global_max_pool(x).sum() + global_avg_pool(x).sum()).backward()
    assert torch.isfinite(feats.grad).all() and torch.isfinite(gem.p.grad)
    # Max: the gradient goes to the arg-max row of each item and channel.
    feats.grad = None
    global_max_pool(x).sum().backward()
    assert float(feats.grad.sum()) == 3 * x.num_channels


def test_broadcasts_match_per_item_loops():
    x = make_batch()
    v = torch.randn(4, 5)
    added, scaled = broadcast_add(x, v), broadcast_mul(x, v)
    for i in range(len(x)):
        b = int(x.batch_index[i])
        torch.testing.assert_close(added.feats[i], x.feats[i] + v[b])
        torch.testing.assert_close(scaled.feats[i], x.feats[i] * v[b])
    assert added.same_coords(x)
    torch.testing.assert_close(broadcast_mul(x, v[:, :1]).feats, x.feats * v[x.batch_index, :1])


def test_feature_wise_layers():
    x = make_batch()
    lin = SparseLinear(5, 3)
    torch.testing.assert_close(lin(x).feats, x.feats @ lin.module.weight.t() + lin.module.bias)
    assert torch.equal(SparseReLU()(x).feats, x.feats.clamp(min=0))
    bn = SparseBatchNorm(5)
    y = bn(x).feats
    torch.testing.assert_close(y.mean(0), torch.zeros(5), atol=1e-6, rtol=0)
    one = SparseTensor(torch.zeros(1, 4, dtype=torch.long), torch.randn(1, 5))
    assert bn(one).feats.shape == (1, 5)  # one voxel in training: running statistics, no error


def test_eca_layer_matches_its_definition():
    assert [eca_kernel_size(c) for c in (16, 32, 64, 128, 256, 512)] == [3, 3, 3, 5, 5, 5]
    x = make_batch(channels=64)
    eca = ECALayer(64)
    y = eca(x)
    mean = per_item(x, lambda f: f.mean(0))
    attention = torch.sigmoid(F.conv1d(mean[:, None], eca.conv.weight, padding=1)[:, 0])
    torch.testing.assert_close(y.feats, x.feats * attention[x.batch_index])


def _dense_block_reference(block: BasicBlock, x: SparseTensor, eca: bool) -> torch.Tensor:
    """The block on the dense grid (eval mode): conv outputs masked to the active sites."""
    origin = x.coords[:, 1:].min(0).values - 1
    size = int((x.coords[:, 1:] - origin).max()) + 2
    local = x.coords[:, 1:] - origin
    idx = (x.batch_index, slice(None), local[:, 0], local[:, 1], local[:, 2])
    dense = torch.zeros(x.batch_size, x.num_channels, size, size, size)
    dense[x.batch_index, :, local[:, 0], local[:, 1], local[:, 2]] = x.feats
    mask = torch.zeros(x.batch_size, 1, size, size, size)
    mask[x.batch_index, :, local[:, 0], local[:, 1], local[:, 2]] = 1

    def bn(t, norm):
        return F.batch_norm(t, norm.bn.running_mean, norm.bn.running_var, norm.bn.weight, norm.bn.bias, False)

    h = F.relu(bn(F.conv3d(dense, block.conv1.dense_weight(), padding=1), block.norm1)) * mask
    h = bn(F.conv3d(h, block.conv2.dense_weight(), padding=1), block.norm2) * mask
    if eca:
        counts = mask.sum((2, 3, 4)).clamp(min=1)
        mean = h.sum((2, 3, 4)) / counts
        att = torch.sigmoid(
            F.conv1d(mean[:, None], block.eca.conv.weight, padding=block.eca.conv.padding)[:, 0]
        )
        h = h * att[:, :, None, None, None]
    return F.relu(h + dense)[idx]


def test_blocks_match_dense_reference():
    x = make_batch(channels=8)
    for cls in (BasicBlock, ECABasicBlock):
        block = cls(8, 8).eval()
        for norm in (block.norm1, block.norm2):  # non-trivial statistics
            norm.bn.running_mean.uniform_(-0.5, 0.5)
            norm.bn.running_var.uniform_(0.5, 2.0)
            norm.bn.weight.data.uniform_(0.5, 1.5)
        y = block(x)
        ref = _dense_block_reference(block, x, eca=cls is ECABasicBlock)
        torch.testing.assert_close(y.feats, ref, atol=1e-5, rtol=1e-4)


def test_block_with_projection_and_stride():
    x = make_batch(channels=4)
    block = ECABasicBlock(4, 6, stride=2)
    y = block(x)
    assert y.num_channels == 6 and y.stride == 2
    y.feats.sum().backward()
    assert all(p.grad is not None for p in block.parameters() if p.requires_grad)
