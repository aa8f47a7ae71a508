"""SparseTensor helpers and voxelize."""

from __future__ import annotations

import pytest
import torch

from agplace.sparse import SparseTensor, voxelize

pytestmark = pytest.mark.usefixtures("one_thread")


def test_sparse_tensor_helpers():
    coords = torch.tensor([[0, 1, 2, 3], [2, 0, 0, 0], [0, -1, 2, 3], [2, 1, 0, 0]], dtype=torch.int32)
    feats = torch.arange(8.0).reshape(4, 2)
    x = SparseTensor(coords, feats, batch_size=4)
    assert x.coords.dtype == torch.long and x.batch_size == 4 and len(x) == 4 and x.stride == 1
    assert x.counts().tolist() == [2, 0, 2, 0]
    xyz, f = x.item(1)
    assert xyz.shape == (0, 3) and f.shape == (0, 2)
    xyz, f = x.item(0)
    assert xyz.tolist() == [[1, 2, 3], [-1, 2, 3]] and f.tolist() == [[0, 1], [4, 5]]
    assert len(x.decompose()) == 4
    dense = x.to_dense()
    assert dense.shape == (4, 2, 3, 3, 4)  # bounding box from origin (-1, 0, 0)
    assert dense[0, :, 2, 2, 3].tolist() == [0, 1] and dense[0, :, 0, 2, 3].tolist() == [4, 5]
    assert dense[2, :, 1, 0, 0].tolist() == [2, 3] and dense[2, :, 2, 0, 0].tolist() == [6, 7]
    assert float(dense.abs().sum()) == float(feats.sum())
    assert SparseTensor(coords, feats).batch_size == 3
    y = x.replace_feats(feats * 2)
    assert y.same_coords(x) and torch.equal((x + y).feats, feats * 3)
    with pytest.raises(ValueError, match="same coordinate set"):
        _ = x + SparseTensor(coords, feats)


def test_sparse_tensor_bad_input():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        SparseTensor(torch.zeros(3, 3, dtype=torch.long), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="integer"):
        SparseTensor(torch.zeros(3, 4), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="N = 3"):
        SparseTensor(torch.zeros(3, 4, dtype=torch.long), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="batch indices"):
        SparseTensor(torch.tensor([[3, 0, 0, 0]]), torch.zeros(1, 1), batch_size=2)


def test_voxelize_merges_duplicates_with_mean_features():
    pts = torch.tensor(
        [
            [0.1, 0.1, 0.1, 0.2],
            [0.4, 0.2, 0.3, 0.6],  # same 0.5 m voxel as the first
            [0.1, 0.1, 0.1, 0.2],  # exact duplicate
            [-0.1, 0.0, 0.0, 1.0],  # floor(-0.2) = -1
            [1.2, -3.3, 0.5, 0.0],
        ]
    )
    x = voxelize([pts], 0.5, features=("ones", "reflectance", "offset"))
    assert x.coords.tolist() == [[0, -1, 0, 0], [0, 0, 0, 0], [0, 2, -7, 1]]
    f = x.feats
    assert f.shape == (3, 5) and torch.equal(f[:, 0], torch.ones(3))
    torch.testing.assert_close(f[1, 1], torch.tensor((0.2 + 0.6 + 0.2) / 3))
    expected_offset = torch.tensor([0.2 + 0.8 + 0.2, 0.2 + 0.4 + 0.2, 0.2 + 0.6 + 0.2]) / 3 - 0.5
    torch.testing.assert_close(f[1, 2:], expected_offset)
    assert bool((f[:, 2:] >= -0.5).all()) and bool((f[:, 2:] < 0.5).all())


def test_voxelize_batches_empty_and_nan_clouds():
    gen = torch.Generator().manual_seed(0)
    cloud = torch.randn(500, 4, generator=gen) * 5
    nan_only = torch.full((10, 4), float("nan"))
    with_bad = torch.cat([cloud[:100], torch.tensor([[float("inf"), 0, 0, 0], [0, float("nan"), 0, 1]])])
    x = voxelize([cloud, torch.zeros(0, 4), nan_only, with_bad], 1.0)
    assert x.batch_size == 4 and x.counts()[1:3].tolist() == [0, 0]
    ref = voxelize([cloud[:100]], 1.0)
    assert torch.equal(x.item(3)[0], ref.coords[:, 1:])
    batched = voxelize(torch.stack([cloud[:100], cloud[100:200]]), 1.0)
    assert batched.batch_size == 2
    assert torch.equal(batched.item(0)[0], ref.coords[:, 1:])
    everything_nan = voxelize([nan_only], 0.5)
    assert len(everything_nan) == 0 and everything_nan.batch_size == 1


def test_voxelize_is_bitwise_independent_of_point_order():
    gen = torch.Generator().manual_seed(1)
    cloud = torch.cat([torch.randn(3000, 3, generator=gen) * 4, torch.rand(3000, 1, generator=gen)], 1)
    a = voxelize([cloud], 0.5, features=("reflectance", "offset", "ones"))
    b = voxelize(
        [cloud[torch.randperm(3000, generator=gen)]], 0.5, features=("reflectance", "offset", "ones")
    )
    assert torch.equal(a.coords, b.coords) and torch.equal(a.feats, b.feats)


def test_voxelize_far_coordinates():
    cloud = torch.tensor([[100_000.2, -99_999.9, 3.0], [-100_000.3, 100_000.1, -2.0]], dtype=torch.float64)
    x = voxelize([cloud], 0.5)
    assert x.coords[:, 1:].tolist() == [[-200_001, 200_000, -4], [200_000, -200_000, 6]]


def test_voxelize_bad_input_names_the_shape():
    with pytest.raises(ValueError, match=r"\(7,\)"):
        voxelize(torch.zeros(7), 0.5)
    with pytest.raises(ValueError, match=r"\(7, 2\)"):
        voxelize([torch.zeros(7, 2)], 0.5)
    with pytest.raises(ValueError, match=r"\(7, 3\).*reflectance"):
        voxelize([torch.zeros(7, 3)], 0.5, features=("reflectance",))
    with pytest.raises(ValueError, match="unknown voxel features"):
        voxelize([torch.zeros(7, 3)], 0.5, features=("intensity",))
    with pytest.raises(ValueError, match="positive"):
        voxelize([torch.zeros(7, 3)], 0.0)
    with pytest.raises(ValueError, match="at least one point cloud"):
        voxelize([], 0.5)


def test_to_device_copies_with_a_fresh_manager():
    x = SparseTensor(torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0]]), torch.randn(2, 3), batch_size=3)
    y = x.to("cpu")
    assert torch.equal(y.coords, x.coords) and torch.equal(y.feats, x.feats)
    assert y.batch_size == 3 and y.manager is not x.manager


def test_voxelize_position_feature_is_the_mean_point_in_tens_of_metres():
    from agplace.sparse.voxelize import POSITION_SCALE

    pts = torch.tensor([[12.2, -3.4, 0.6], [12.8, -3.2, 0.2], [-5.0, 7.0, 1.0]])
    st = voxelize([pts], 1.0, ("ones", "position"))
    assert st.feats.shape == (2, 4)
    row = {tuple(c[1:].tolist()): f for c, f in zip(st.coords, st.feats)}
    torch.testing.assert_close(row[(12, -4, 0)], torch.tensor([1.0, 12.5, -3.3, 0.4]) / torch.tensor(
        [1.0, POSITION_SCALE, POSITION_SCALE, POSITION_SCALE]))


def test_coord_key_refuses_arguments_it_would_ignore():
    """With coord_key, coords / stride / batch_size must agree with the registered set: a mismatch is an
    error, not silently replaced by the manager's values."""
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [1, 2, 3, 4]])
    x = SparseTensor(coords, torch.ones(3, 2))
    same = SparseTensor(x.coords, torch.zeros(3, 2), manager=x.manager, coord_key=x.coord_key)
    assert same.coord_key == x.coord_key and same.stride == 1
    # equal values in another tensor (or dtype) are the same set
    assert SparseTensor(coords.int(), torch.zeros(3, 2), manager=x.manager, coord_key=x.coord_key).coords is x.coords
    with pytest.raises(ValueError, match="not the coordinate set"):
        SparseTensor(coords[:2], torch.zeros(2, 2), manager=x.manager, coord_key=x.coord_key)
    with pytest.raises(ValueError, match="not the coordinate set"):
        SparseTensor(coords + 1, torch.zeros(3, 2), manager=x.manager, coord_key=x.coord_key)
    with pytest.raises(ValueError, match="stride 2 differs"):
        SparseTensor(x.coords, torch.zeros(3, 2), stride=2, manager=x.manager, coord_key=x.coord_key)
    with pytest.raises(ValueError, match="batch_size 5 differs"):
        SparseTensor(x.coords, torch.zeros(3, 2), batch_size=5, manager=x.manager, coord_key=x.coord_key)
    with pytest.raises(ValueError, match="needs the manager"):
        SparseTensor(x.coords, torch.zeros(3, 2), coord_key=x.coord_key)
