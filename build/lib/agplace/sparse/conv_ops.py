"""Sparse convolution over a kernel map: one autograd Function with a hand-written backward pass.

Two ways to evaluate it, chosen per call from the channel widths:

offset loop: per kernel offset, gather the input rows of its pairs (``index_select``), one
matmul with that offset's weight, and ``index_add_`` into the output; small offsets are grouped so one
gather and one scatter serve several, empty offsets are skipped and the identity offset (the centre of a
submanifold conv) is a plain matmul. Work is proportional to the number of pairs.

neighbour table: an output-major neighbour table [N_out, K'] (missing neighbours point at an extra zero
row) gathers a [rows, K' * C_in] block per chunk of outputs and multiplies it by the flattened weight in
one GEMM: no scatter at all, but work proportional to ``N_out * K'``. It wins when the table is well
filled or ``C_in`` is small (the first conv on 1-channel voxels); the backward pass for the input uses
the input-major table the same way.

Both keep no per-pair intermediates for backward (the gathers are recomputed), so their memory is that
of the inputs and outputs plus one chunk. Weight layout: [K, C_in, C_out], offsets in kernel_map order.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from agplace.sparse.kernel_map import KernelMap

_CHUNK_ELEMENTS = 1 << 20  # floats in one gathered neighbour-table block (4 MiB in float32)


def _table_gemm(src: Tensor, table: Tensor, weight_flat: Tensor) -> Tensor:
    """``out[r] = concat_j padded(src)[table[r, j]] @ weight_flat``, in row chunks.

    src [N, C]; table [M, K'] (N = the zero row); weight_flat [K' * C, C_out] -> [M, C_out].
    """
    padded = torch.cat([src, src.new_zeros(1, src.shape[1])], dim=0)
    out = src.new_empty(table.shape[0], weight_flat.shape[1])
    width = table.shape[1] * src.shape[1]
    step = max(1, _CHUNK_ELEMENTS // max(1, width))
    for s in range(0, table.shape[0], step):
        block = padded.index_select(0, table[s : s + step].reshape(-1)).view(-1, width)
        torch.mm(block, weight_flat, out=out[s : s + step])
    return out


def _table_weight_grad(src: Tensor, table: Tensor, grad_out: Tensor) -> Tensor:
    """``sum_r gathered(src, table)[r]^T grad_out[r]``: [K' * C_in, C_out]."""
    padded = torch.cat([src, src.new_zeros(1, src.shape[1])], dim=0)
    width = table.shape[1] * src.shape[1]
    acc = src.new_zeros(width, grad_out.shape[1])
    step = max(1, _CHUNK_ELEMENTS // max(1, width))
    for s in range(0, table.shape[0], step):
        block = padded.index_select(0, table[s : s + step].reshape(-1)).view(-1, width)
        acc.addmm_(block.t(), grad_out[s : s + step])
    return acc


TABLE_MAX_CHANNELS = 4
"""Use the neighbour table when the gathered side has at most this many channels. Measured on the
2-core benchmark CPU (41 k voxels of 8 scans): the table was ~2x faster for 5x5x5 1->64 and ~1.2x for
3x3x3 4->32, and slower from C_in = 8 on (1.3x at 8->32, 2.5x at 32->32); see
benchmarks/results/sparse_conv.json, "conv_algorithms". At the density of real data (a 34.7 k-voxel
accumulated drive scan, fill 0.34) the offset loop's GEMMs run near the core's fp32 peak and are half
(32 channels) to ~3/4 (64) of its one-thread time; larger or smaller offset groups, ``scatter_add_``
on an expanded index and a per-offset ``index_put_`` were equal or slower there, so the loop is kept
as it is (benchmarks/README.md, sparse_conv.py)."""


_GROUP_ELEMENTS = 1 << 19  # floats in one gathered block of the offset loop (2 MiB in float32)


def _group_rows(c_in: int, c_out: int) -> int:
    return max(1, _GROUP_ELEMENTS // max(c_in, c_out))


def _offset_loop_forward(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """Groups of offsets: one gather, a GEMM per offset, one ``index_add_``; two buffers reused throughout."""
    c_in, c_out = weight.shape[1], weight.shape[2]
    if kmap.identity is not None:
        out = torch.mm(feats, weight[kmap.identity])
    else:
        out = feats.new_zeros(kmap.num_out, c_out)
    groups = kmap.groups(_group_rows(c_in, c_out))
    if not groups:
        return out
    rows = max(g.in_rows.numel() for g in groups)
    gather_buf, product_buf = feats.new_empty(rows, c_in), feats.new_empty(rows, c_out)
    for group in groups:
        m = group.in_rows.numel()
        gathered = torch.index_select(feats, 0, group.in_rows, out=gather_buf[:m])
        product = product_buf[:m]
        b = group.bounds
        for j, k in enumerate(group.offsets):
            torch.mm(gathered[b[j] : b[j + 1]], weight[k], out=product[b[j] : b[j + 1]])
        out.index_add_(0, group.out_rows, product)
    return out


def _offset_loop_weight_grad(feats: Tensor, grad_out: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """``grad_W[k] = feats[in_k]^T grad_out[out_k]`` over the same offset groups."""
    grad_w = torch.zeros_like(weight)
    c_in, c_out = weight.shape[1], weight.shape[2]
    if kmap.identity is not None:
        torch.mm(feats.t(), grad_out, out=grad_w[kmap.identity])
    groups = kmap.groups(_group_rows(c_in, c_out))
    if not groups:
        return grad_w
    rows = max(g.in_rows.numel() for g in groups)
    feats_buf, grad_buf = feats.new_empty(rows, c_in), feats.new_empty(rows, c_out)
    for group in groups:
        m = group.in_rows.numel()
        gathered = torch.index_select(feats, 0, group.in_rows, out=feats_buf[:m])
        g = torch.index_select(grad_out, 0, group.out_rows, out=grad_buf[:m])
        b = group.bounds
        for j, k in enumerate(group.offsets):
            torch.mm(gathered[b[j] : b[j + 1]].t(), g[b[j] : b[j + 1]], out=grad_w[k])
    return grad_w


class _SparseConv(torch.autograd.Function):
    """out = sum_k scatter(out_rows[k], gather(feats, in_rows[k]) @ W[k]); see the module docstring."""

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        c_in, c_out = weight.shape[1], weight.shape[2]
        if kmap.num_out == 0:
            return feats.new_zeros(0, c_out)
        if c_in <= TABLE_MAX_CHANNELS:
            table, used = kmap.out_table()
            if used.numel() == 0:
                return feats.new_zeros(kmap.num_out, c_out)
            return _table_gemm(feats, table, weight.index_select(0, used).reshape(-1, c_out))
        return _offset_loop_forward(feats, weight, kmap)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:  # type: ignore[override]
        # a backward pass inside an autocast region stays in the forward's dtype (see sparse_conv)
        with torch.autocast(grad_out.device.type, enabled=False):
            return _conv_backward(ctx, grad_out)


def _conv_backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
    """Gradients of :class:`_SparseConv` for its input features and weight."""
    feats, weight = ctx.saved_tensors
    kmap: KernelMap = ctx.kmap
    grad_out = grad_out.contiguous().to(feats.dtype)
    _, c_in, c_out = weight.shape
    grad_in = grad_w = None
    if ctx.needs_input_grad[0]:
        if c_out <= TABLE_MAX_CHANNELS:
            table, used = kmap.in_table()
            grad_in = torch.zeros_like(feats)
            if used.numel() and kmap.num_in and kmap.num_out:
                w_t = weight.index_select(0, used).transpose(1, 2).reshape(-1, c_in)  # [K' * C_out, C_in]
                grad_in = _table_gemm(grad_out, table, w_t)
        else:
            # The input gradient is the transposed conv of grad_out with W[k]^T.
            grad_in = _offset_loop_forward(grad_out, weight.transpose(1, 2), kmap.transposed())
    if ctx.needs_input_grad[1]:
        if c_in <= TABLE_MAX_CHANNELS:
            grad_w = torch.zeros_like(weight)
            table, used = kmap.out_table()
            if used.numel() and kmap.num_out:
                grad_w[used] = _table_weight_grad(feats, table, grad_out).view(-1, c_in, c_out)
        else:
            grad_w = _offset_loop_weight_grad(feats, grad_out, weight, kmap)
    return grad_in, grad_w, None


def sparse_conv(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """Sparse conv over a kernel map. feats [N_in, C_in], weight [K, C_in, C_out] -> [N_out, C_out].

    Chooses the neighbour-table GEMM for narrow inputs (``C_in <= TABLE_MAX_CHANNELS``) and the
    per-offset gather / GEMM / ``index_add_`` loop otherwise; the results agree to float rounding.
    """
    if weight.ndim != 3 or weight.shape[0] != kmap.kernel_volume or feats.shape[1] != weight.shape[1]:
        raise ValueError(
            f"weight {tuple(weight.shape)} does not fit feats {tuple(feats.shape)} and a kernel of "
            f"{kmap.kernel_volume} offsets"
        )
    if feats.shape[0] != kmap.num_in:
        raise ValueError(f"feats has {feats.shape[0]} rows, the kernel map expects {kmap.num_in}")
    device = feats.device.type
    if torch.is_autocast_enabled(device):
        # the gather / GEMM / scatter kernels write into preallocated buffers of one dtype: under
        # mixed precision run them in float32 (the rest of the network keeps its autocast dtype)
        with torch.autocast(device, enabled=False):
            return _SparseConv.apply(feats.float(), weight.float(), kmap)
    return _SparseConv.apply(feats, weight, kmap)


def pointwise_conv(feats: Tensor, weight: Tensor) -> Tensor:
    """A kernel-1 conv: ``feats [N, C_in] @ weight [C_in, C_out]``; under autocast in float32 like
    :func:`sparse_conv`, so every sparse convolution is computed the same way whatever the kernel."""
    device = feats.device.type
    if torch.is_autocast_enabled(device):
        with torch.autocast(device, enabled=False):
            return feats.float() @ weight.float()
    return feats @ weight


def offset_loop_conv(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """Forward-only per-offset gather / GEMM / ``index_add_`` (benchmarks compare it with the table)."""
    return _offset_loop_forward(feats, weight, kmap)


def table_conv(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """Forward-only neighbour-table GEMM (benchmarks compare it with the offset loop)."""
    table, used = kmap.out_table()
    if used.numel() == 0 or kmap.num_out == 0:
        return feats.new_zeros(kmap.num_out, weight.shape[2])
    return _table_gemm(feats, table, weight.index_select(0, used).reshape(-1, weight.shape[2]))
