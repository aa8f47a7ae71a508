"""Sparse convs against F.conv3d / F.conv_transpose3d on the zero-filled dense grid, forward and backward."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from agplace.sparse import (
    CoordinateManager,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
)

pytestmark = pytest.mark.usefixtures("one_thread")


ATOL, RTOL = 1e-5, 1e-4


def random_coords(
    gen: torch.Generator, batch_size: int, extent: int, density: float, origin=(0, 0, 0), empty=(1,)
) -> torch.Tensor:
    """Unique (b, x, y, z) rows: each site of an extent^3 box is active with probability `density`."""
    rows = []
    axis = torch.arange(extent)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    for b in range(batch_size):
        if b in empty:
            continue
        keep = torch.rand(grid.shape[0], generator=gen) < density
        xyz = grid[keep] + torch.tensor(origin)
        rows.append(torch.cat([torch.full((xyz.shape[0], 1), b), xyz], 1))
    coords = torch.cat(rows, 0) if rows else torch.zeros(0, 4, dtype=torch.long)
    return coords[torch.randperm(coords.shape[0], generator=gen)]  # rows in no particular order


def to_grid(coords: torch.Tensor, feats: torch.Tensor, batch_size: int, origin: torch.Tensor, size: int):
    """Dense [B, C, S, S, S] float64 grid with feats at coords - origin (differentiable in feats)."""
    local = coords[:, 1:] - origin
    assert bool((local >= 0).all()) and bool((local < size).all())
    dense = torch.zeros(batch_size, size, size, size, feats.shape[1], dtype=torch.float64)
    dense = dense.index_put((coords[:, 0], local[:, 0], local[:, 1], local[:, 2]), feats.double())
    return dense.permute(0, 4, 1, 2, 3)


def read(dense: torch.Tensor, coords: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    local = coords[:, 1:] - origin
    return dense[coords[:, 0], :, local[:, 0], local[:, 1], local[:, 2]]


def grads(out: torch.Tensor, weight_out: torch.Tensor, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
    return list(torch.autograd.grad((out * weight_out).sum(), inputs))


def check_close(ours: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    torch.testing.assert_close(
        ours.double(), ref.double(), atol=ATOL, rtol=RTOL, msg=lambda m: f"{what}: {m}"
    )


@pytest.mark.parametrize("table_limit", [1 << 24, 0], ids=["direct-table", "searchsorted"])
@pytest.mark.parametrize(
    "kernel,dilation,c_in,c_out,bias",
    [(1, 1, 5, 6, False), (3, 1, 2, 3, False), (3, 1, 6, 5, True), (5, 1, 3, 7, False), (3, 2, 6, 4, False)],
)
def test_submanifold_matches_dense(kernel, dilation, c_in, c_out, bias, table_limit):
    gen = torch.Generator().manual_seed(kernel * 100 + dilation * 10 + c_in)
    batch_size, extent = 3, 7
    coords = random_coords(gen, batch_size, extent, 0.35, origin=(-4, 2, -9))
    feats = torch.randn(coords.shape[0], c_in, generator=gen, requires_grad=True)
    conv = SparseConv3d(c_in, c_out, kernel, dilation=dilation, bias=bias)
    manager = CoordinateManager(batch_size, table_limit=table_limit)
    x = SparseTensor(coords, feats, manager=manager)
    y = conv(x)
    assert torch.equal(y.coords, coords) and y.feats.shape == (coords.shape[0], c_out)

    pad = dilation * (kernel // 2)
    origin = coords[:, 1:].min(0).values - pad
    size = extent + 2 * pad
    dense_in = to_grid(coords, feats, batch_size, origin, size)
    w64 = conv.dense_weight().double()
    b64 = conv.bias.double() if bias else None
    ref = read(F.conv3d(dense_in, w64, b64, padding=pad, dilation=dilation), coords, origin)
    check_close(y.feats, ref, "forward")

    upstream = torch.randn(y.feats.shape, generator=gen)
    params = [feats, conv.weight] + ([conv.bias] if bias else [])
    g_ours = grads(y.feats, upstream, params)
    g_ref = grads(ref, upstream.double(), params)
    for name, a, b in zip(["feats", "weight", "bias"], g_ours, g_ref):
        check_close(a, b, f"grad {name}")


@pytest.mark.parametrize(
    "kernel,stride,dilation,c_in,c_out",
    [
        (2, 2, 1, 3, 4),
        (2, 2, 1, 6, 5),
        (1, 2, 1, 5, 3),
        (3, 2, 1, 2, 6),
        (3, 2, 1, 6, 2),
        (5, 2, 1, 6, 5),
        (3, 3, 1, 5, 5),
        (2, 2, 2, 6, 3),
    ],
)
def test_strided_matches_dense(kernel, stride, dilation, c_in, c_out):
    gen = torch.Generator().manual_seed(kernel * 100 + stride * 10 + c_in)
    batch_size, extent = 3, 8
    coords = random_coords(gen, batch_size, extent, 0.3, origin=(-5, -13, 3))
    feats = torch.randn(coords.shape[0], c_in, generator=gen, requires_grad=True)
    conv = SparseConv3d(c_in, c_out, kernel, stride=stride, dilation=dilation)
    y = conv(SparseTensor(coords, feats, batch_size=batch_size))
    expected = coords.clone()
    expected[:, 1:] = torch.div(expected[:, 1:], stride, rounding_mode="floor")
    expected = torch.unique(expected, dim=0)
    assert torch.equal(torch.unique(y.coords, dim=0), expected) and y.coords.shape == expected.shape
    assert y.stride == stride

    pad = dilation * ((kernel - 1) // 2)
    margin = stride * (pad + dilation * kernel)  # a multiple of the stride, room for every tap
    origin_fine = torch.div(coords[:, 1:].min(0).values, stride, rounding_mode="floor") * stride - margin
    size = extent + 2 * margin + stride
    dense_in = to_grid(coords, feats, batch_size, origin_fine, size)
    dense_out = F.conv3d(
        dense_in, conv.dense_weight().double(), stride=stride, padding=pad, dilation=dilation
    )
    origin_coarse = origin_fine // stride
    ref = read(dense_out, y.coords, origin_coarse)
    check_close(y.feats, ref, "forward")

    upstream = torch.randn(y.feats.shape, generator=gen)
    g_ours = grads(y.feats, upstream, [feats, conv.weight])
    g_ref = grads(ref, upstream.double(), [feats, conv.weight])
    check_close(g_ours[0], g_ref[0], "grad feats")
    check_close(g_ours[1], g_ref[1], "grad weight")


@pytest.mark.parametrize("coarse_from", ["downsampled", "arbitrary"])
@pytest.mark.parametrize("kernel,stride,c_in,c_out", [(2, 2, 3, 4), (2, 2, 6, 5), (3, 2, 6, 3), (1, 2, 2, 6)])
def test_transposed_matches_dense(kernel, stride, c_in, c_out, coarse_from):
    gen = torch.Generator().manual_seed(kernel * 100 + c_in * 10 + len(coarse_from))
    batch_size, extent = 3, 8
    fine_coords = random_coords(gen, batch_size, extent, 0.3, origin=(-6, 4, -2))
    manager = CoordinateManager(batch_size)
    fine = SparseTensor(fine_coords, torch.zeros(fine_coords.shape[0], 1), manager=manager)
    if coarse_from == "downsampled":
        coarse_coords = manager.coords(manager.downsample(fine.coord_key, stride))
    else:  # any set at the coarse stride, partly overlapping the fine set's parents
        coarse_coords = random_coords(
            gen, batch_size, extent // stride + 1, 0.5, origin=(-3, 2, -1), empty=()
        )
    feats = torch.randn(coarse_coords.shape[0], c_in, generator=gen, requires_grad=True)
    coarse = SparseTensor(coarse_coords, feats, stride=stride, manager=manager)
    conv = SparseConvTranspose3d(c_in, c_out, kernel, stride=stride)
    y = conv(coarse, fine)
    assert torch.equal(y.coords, fine_coords) and y.feats.shape == (fine_coords.shape[0], c_out)

    pad = (kernel - 1) // 2
    lo = torch.minimum(coarse_coords[:, 1:].min(0).values, fine_coords[:, 1:].min(0).values // stride)
    origin_coarse = lo - 2
    size_c = extent // stride + 8
    dense_in = to_grid(coarse_coords, feats, batch_size, origin_coarse, size_c)
    dense_out = F.conv_transpose3d(
        dense_in, conv.dense_weight().double(), stride=stride, padding=pad, output_padding=stride - 1
    )
    ref = read(dense_out, fine_coords, origin_coarse * stride)
    check_close(y.feats, ref, "forward")

    upstream = torch.randn(y.feats.shape, generator=gen)
    g_ours = grads(y.feats, upstream, [feats, conv.weight])
    g_ref = grads(ref, upstream.double(), [feats, conv.weight])
    check_close(g_ours[0], g_ref[0], "grad feats")
    check_close(g_ours[1], g_ref[1], "grad weight")


def test_float64_is_exact_to_rounding():
    """In float64 the sparse conv equals the dense one to ~1e-12: the same sums, only reordered."""
    gen = torch.Generator().manual_seed(7)
    coords = random_coords(gen, 2, 9, 0.4, empty=())
    for c_in in (3, 8):  # both kernels: neighbour table and offset loop
        feats = torch.randn(coords.shape[0], c_in, generator=gen, dtype=torch.float64)
        conv = SparseConv3d(c_in, 4, 3).double()
        y = conv(SparseTensor(coords, feats))
        origin = coords[:, 1:].min(0).values - 1
        ref = read(
            F.conv3d(to_grid(coords, feats, 2, origin, 11), conv.dense_weight(), padding=1), coords, origin
        )
        torch.testing.assert_close(y.feats, ref, atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("centre", [(200_000, -200_000, 17), (-199_990, 199_995, -40)])
def test_coordinates_near_100_km(centre):
    """+-100 km at 0.5 m voxels is +-200 000 voxels; two items far apart in one batch."""
    gen = torch.Generator().manual_seed(3)
    a = random_coords(gen, 1, 6, 0.4, origin=centre, empty=())
    b = random_coords(gen, 1, 6, 0.4, origin=(-centre[0], -centre[1], 5), empty=())
    b[:, 0] = 1
    coords = torch.cat([a, b])
    feats = torch.randn(coords.shape[0], 3, generator=gen)
    conv = SparseConv3d(3, 4, 3)
    down = SparseConv3d(3, 2, 2, stride=2)
    x = SparseTensor(coords, feats)
    y, z = conv(x), down(x)
    for item in (0, 1):
        mask = coords[:, 0] == item
        c_item = coords[mask].clone()
        c_item[:, 0] = 0
        origin = c_item[:, 1:].min(0).values - 1
        ref = read(
            F.conv3d(to_grid(c_item, feats[mask], 1, origin, 8), conv.dense_weight().double(), padding=1),
            c_item,
            origin,
        )
        check_close(y.feats[mask], ref, f"item {item} subm")
        origin2 = torch.div(origin - 1, 2, rounding_mode="floor") * 2
        dense = F.conv3d(to_grid(c_item, feats[mask], 1, origin2, 10), down.dense_weight().double(), stride=2)
        zmask = z.coords[:, 0] == item
        zc = z.coords[zmask].clone()
        zc[:, 0] = 0
        check_close(z.feats[zmask], read(dense, zc, origin2 // 2), f"item {item} strided")


def test_batch_with_empty_items_and_all_empty():
    conv = SparseConv3d(2, 3, 3)
    down = SparseConv3d(3, 4, 2, stride=2)
    up = SparseConvTranspose3d(4, 3, 2, stride=2)
    gen = torch.Generator().manual_seed(11)
    coords = random_coords(gen, 4, 5, 0.4, empty=(0, 3))
    x = SparseTensor(coords, torch.randn(coords.shape[0], 2, generator=gen), batch_size=4)
    y = conv(x)
    z = down(y)
    w = up(z, y)
    assert set(z.coords[:, 0].tolist()) == {1, 2} and w.feats.shape == (coords.shape[0], 3)
    empty = SparseTensor(
        torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 2, requires_grad=True), batch_size=3
    )
    ey = conv(empty)
    ez = down(ey)
    ew = up(ez, ey)
    assert ey.feats.shape == (0, 3) and ez.feats.shape == (0, 4) and ew.feats.shape == (0, 3)
    ew.feats.sum().backward()
    assert conv.weight.grad is not None and float(conv.weight.grad.abs().sum()) == 0.0


def test_kernel_maps_are_built_once_and_shared():
    gen = torch.Generator().manual_seed(5)
    coords = random_coords(gen, 2, 6, 0.4, empty=())
    x = SparseTensor(coords, torch.randn(coords.shape[0], 4, generator=gen))
    c1, c2 = SparseConv3d(4, 4, 3), SparseConv3d(4, 4, 3)
    d1, d2 = SparseConv3d(4, 4, 2, stride=2), SparseConv3d(4, 4, 2, stride=2)
    y = c2(c1(x))
    a, b = d1(y), d2(x)
    assert a.same_coords(b)
    manager = x.manager
    assert len(manager._maps) == 2 and len(manager._down) == 1
    assert manager.kernel_map(x.coord_key, x.coord_key, 3, 1, 1) is manager.kernel_map(
        x.coord_key, x.coord_key, 3, 1, 1
    )
    up = SparseConvTranspose3d(4, 4, 2, stride=2)
    up(a, x)
    assert len(manager._maps) == 2  # the transposed conv reuses the strided conv's map


def test_duplicate_coordinates_are_an_error():
    coords = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3], [0, 0, 0, 0]])
    x = SparseTensor(coords, torch.randn(3, 2))
    with pytest.raises(ValueError, match="duplicate"):
        SparseConv3d(2, 2, 3)(x)


def test_bad_arguments_are_errors():
    with pytest.raises(ValueError, match="odd kernel"):
        SparseConv3d(2, 2, 2)
    with pytest.raises(ValueError, match="stride >= 2"):
        SparseConvTranspose3d(2, 2, 2, stride=1)
    x = SparseTensor(torch.tensor([[0, 0, 0, 0]]), torch.randn(1, 3))
    with pytest.raises(ValueError, match="expects 2 channels"):
        SparseConv3d(2, 2, 3)(x)
    other = SparseTensor(torch.tensor([[0, 0, 0, 0]]), torch.randn(1, 2), stride=2)
    with pytest.raises(ValueError, match="same coordinate manager"):
        SparseConvTranspose3d(2, 2)(other, SparseTensor(torch.tensor([[0, 0, 0, 0]]), torch.randn(1, 2)))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    gen = torch.Generator().manual_seed(13)
    coords = random_coords(gen, 3, 8, 0.3)
    feats = torch.randn(coords.shape[0], 6, generator=gen)
    convs = [SparseConv3d(6, 5, 3), SparseConv3d(5, 4, 2, stride=2), SparseConv3d(4, 3, 5)]
    x_cpu = SparseTensor(coords, feats, batch_size=3)
    x_gpu = SparseTensor(coords.cuda(), feats.cuda(), batch_size=3)
    for conv in convs:
        x_cpu = conv(x_cpu)
        x_gpu = conv.cuda()(x_gpu)
        conv.cpu()
    torch.testing.assert_close(x_gpu.feats.cpu(), x_cpu.feats, atol=ATOL, rtol=RTOL)
    assert torch.equal(x_gpu.coords.cpu(), x_cpu.coords)
