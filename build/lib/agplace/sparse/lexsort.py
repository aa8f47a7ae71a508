"""Lexicographic argsort of an integer key and float columns in about one ``torch.sort``.

Why: ``voxelize`` orders points by (voxel, feature columns) so that per-voxel sums do not depend on the
input order; one stable sort per column made that ordering most of its run time. Here a float32
column's bit pattern, sign-folded into an order-preserving 32-bit code, rides in the low bits of the
key, so one sort orders by (key, first column); only the rows still tied after it are ordered by the
remaining columns. Codes below 2^53 are sorted as float64, which ``torch.sort`` does about twice as
fast as int64 on CPU.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

_HALF_U32 = 2**31
_LOW31 = 0x7FFF_FFFF
_EXACT_FLOAT = 2**53  # integers up to 2^53 are exact in float64


def float32_order_code(x: Tensor) -> Tensor:
    """int32 codes of a finite float32 column [N] that order exactly as the floats do.

    -0.0 and +0.0 get one code: they compare equal, as they do in ``torch.sort``.
    """
    if x.ndim != 1 or x.dtype != torch.float32:
        raise ValueError(f"float32_order_code needs a float32 column [N], got {x.dtype} {tuple(x.shape)}")
    bits = (x + 0.0).view(torch.int32)  # + 0.0 turns -0.0 into +0.0
    return bits ^ ((bits >> 31) & _LOW31)  # negative floats: larger magnitude, smaller code


def _argsort(code: Tensor, bound: int, stable: bool) -> Tensor:
    """Ascending order of integer codes in ``[0, bound)``; sorted as float64 (exact) where it allows."""
    if bound <= _EXACT_FLOAT:
        code = code.to(torch.float64)
    return torch.sort(code, stable=stable).indices


def _first_pass(key: Tensor, key_bound: int, column: Tensor) -> tuple[Tensor, Tensor]:
    """Order by (key, column) and, in that order, whether row i ties with row i + 1: bool [N - 1]."""
    if column.dtype == torch.float32 and key_bound <= _HALF_U32:
        code32 = float32_order_code(column)
        # key * 2^32 + code lies in [-2^31, key_bound * 2^32): one sort, as float64 while exact.
        if key_bound * 2**32 <= _EXACT_FLOAT:
            code = torch.add(code32.to(torch.float64), key.to(torch.float64), alpha=2**32)
        else:
            code = key * 2**32 + code32.long()
        order = torch.sort(code).indices
        sorted_code = code[order]
        return order, sorted_code[1:] == sorted_code[:-1]
    order = torch.sort(column).indices  # then stably by the key
    order = order[_argsort(key[order], key_bound, stable=True)]
    k, c = key[order], column[order]
    return order, (k[1:] == k[:-1]) & (c[1:] == c[:-1])


def lexsort(key: Tensor, key_bound: int, columns: Sequence[Tensor]) -> Tensor:
    """Order of rows by ``key``, then ``columns[0]``, ``columns[1]``, ... (all ascending, floats as
    ``torch.sort`` compares them: -0.0 equals +0.0).

    Most significant first: one sort by the key with a float32 first column's code in its low bits
    (other columns take a sort of their own, then a stable one by the key), then the rows still tied
    there are ordered by the remaining columns, recursively. Real points rarely tie in a coordinate,
    so (voxel, x, y, z) of float32 points costs about one sort. Rows equal in the key and in every
    column may come out in any order.

    Args:
        key: int64 [N] with values in ``[0, key_bound)``.
        key_bound: exclusive upper bound of the key (e.g. the number of voxels).
        columns: finite float columns [N] (views are fine).

    Returns:
        permutation int64 [N].
    """
    if not columns:
        return _argsort(key, key_bound, stable=False)
    order, same = _first_pass(key, key_bound, columns[0])
    rest = columns[1:]
    if not rest:
        return order
    left = torch.nonzero(same).squeeze(1)  # position i ties with i + 1
    if not left.numel():
        return order
    # Runs of rows tied in (key, first column), [R] of them: order each run by the remaining columns.
    rows = torch.unique(torch.cat([left, left + 1]))  # sorted positions in some run
    starts = ~torch.isin(rows, left + 1)  # a run starts where a row does not tie with the one before
    run = torch.cumsum(starts, dim=0) - 1  # dense run index, ascending with the position
    sub = order[rows]
    order[rows] = sub[lexsort(run, int(run[-1]) + 1, [c[sub] for c in rest])]
    return order
