"""Kernel maps: for every kernel offset, which input row feeds which output row.

Offset convention (the same as ``F.conv3d`` on the dense grid): kernel index ``a`` in ``[0, k)^3``,
row-major over (x, y, z), has spatial offset ``d = a * dilation - dilation * ((k - 1) // 2)``, and an
output site ``q`` of a stride-``s`` conv reads the input site ``s * q + d``. Stride 1 is submanifold
(output sites = input sites); for a stride-``s`` conv the output sites are ``unique(floor(x / s))``.
A transposed conv uses the same map with input and output swapped.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

from agplace.sparse.keys import CoordIndex, KeyPacker


def kernel_offsets(kernel_size: int, dilation: int = 1, device: torch.device | str = "cpu") -> Tensor:
    """Spatial offsets of a cubic kernel, int64 [k^3, 3], in kernel-index (row-major) order."""
    if kernel_size < 1 or dilation < 1:
        raise ValueError(f"kernel_size and dilation must be >= 1, got {kernel_size}, {dilation}")
    start = -dilation * ((kernel_size - 1) // 2)
    axis = [start + a * dilation for a in range(kernel_size)]
    return torch.tensor(list(itertools.product(axis, axis, axis)), dtype=torch.long, device=device)


class PairGroup:
    """Pairs of several offsets, concatenated: offset ``offsets[j]`` owns rows ``bounds[j]:bounds[j+1]``.

    Attributes:
        offsets: kernel-offset indices in this group.
        bounds: segment boundaries into the concatenated rows, len(offsets) + 1 ints.
        in_rows, out_rows: int64 [M] concatenated input / output rows.
    """

    def __init__(self, offsets: list[int], bounds: list[int], in_rows: Tensor, out_rows: Tensor) -> None:
        self.offsets = offsets
        self.bounds = bounds
        self.in_rows = in_rows
        self.out_rows = out_rows

    @classmethod
    def of(cls, kmap: KernelMap, offsets: list[int]) -> PairGroup:
        bounds = [0]
        for k in offsets:
            bounds.append(bounds[-1] + int(kmap.in_rows[k].numel()))
        in_rows = torch.cat([kmap.in_rows[k] for k in offsets])
        out_rows = torch.cat([kmap.out_rows[k] for k in offsets])
        return cls(offsets, bounds, in_rows, out_rows)


class KernelMap:
    """Input/output row pairs per kernel offset, plus lazily built dense neighbour tables.

    Attributes:
        in_rows, out_rows: per offset, int64 [M_k] row indices (pair j: ``in_rows[k][j] -> out_rows[k][j]``).
        num_in, num_out: rows of the input and output sets.
        identity: offset index whose pairs are exactly ``i -> i`` for every row (submanifold centre), or None.
    """

    def __init__(
        self,
        in_rows: list[Tensor],
        out_rows: list[Tensor],
        num_in: int,
        num_out: int,
        identity: int | None = None,
    ) -> None:
        self.in_rows = in_rows
        self.out_rows = out_rows
        self.num_in = num_in
        self.num_out = num_out
        self.identity = identity
        self._tables: dict[str, tuple[Tensor, Tensor]] = {}
        self._groups: dict[int, list[PairGroup]] = {}
        self._transposed: KernelMap | None = None

    @property
    def kernel_volume(self) -> int:
        return len(self.in_rows)

    @property
    def num_pairs(self) -> int:
        return sum(int(r.numel()) for r in self.in_rows)

    def transposed(self) -> KernelMap:
        """The same pairs with inputs and outputs swapped (cached)."""
        if self._transposed is None:
            identity = self.identity
            self._transposed = KernelMap(self.out_rows, self.in_rows, self.num_out, self.num_in, identity)
            self._transposed._transposed = self
        return self._transposed

    def groups(self, max_rows: int) -> list[PairGroup]:
        """Non-identity, non-empty offsets in consecutive groups of at most ``max_rows`` pairs (cached).

        One gather and one scatter serve a whole group (fewer, larger ops run better on few cores).
        """
        if max_rows not in self._groups:
            groups: list[PairGroup] = []
            current: list[int] = []
            rows = 0
            for k, r in enumerate(self.in_rows):
                if k == self.identity or r.numel() == 0:
                    continue
                if current and rows + r.numel() > max_rows:
                    groups.append(PairGroup.of(self, current))
                    current, rows = [], 0
                current.append(k)
                rows += r.numel()
            if current:
                groups.append(PairGroup.of(self, current))
            self._groups[max_rows] = groups
        return self._groups[max_rows]

    def out_table(self) -> tuple[Tensor, Tensor]:
        """Output-major neighbour table for implicit GEMM.

        Returns (table int32 [num_out, K'], offsets int64 [K']): ``table[o, j]`` is the input row feeding
        output ``o`` through offset ``offsets[j]``, or ``num_in`` (a zero row) where there is none.
        Offsets with no pairs are left out.
        """
        return self._table("out")

    def in_table(self) -> tuple[Tensor, Tensor]:
        """Input-major table: ``table[i, j]`` is the output row that input ``i`` feeds via ``offsets[j]``."""
        return self._table("in")

    def _table(self, side: str) -> tuple[Tensor, Tensor]:
        if side not in self._tables:
            rows_major = self.out_rows if side == "out" else self.in_rows
            rows_other = self.in_rows if side == "out" else self.out_rows
            n_major = self.num_out if side == "out" else self.num_in
            fill = self.num_in if side == "out" else self.num_out
            used = [k for k, r in enumerate(rows_major) if r.numel()]
            device = rows_major[0].device if rows_major else torch.device("cpu")
            # int32 halves the table (index_select takes int32 indices); row counts stay below 2^31.
            table = torch.full((n_major * len(used),), fill, dtype=torch.int32, device=device)
            if used:
                major = torch.cat([rows_major[k] for k in used])
                counts = torch.tensor([rows_major[k].numel() for k in used], device=device)
                column = torch.repeat_interleave(torch.arange(len(used), device=device), counts)
                table[major * len(used) + column] = torch.cat([rows_other[k] for k in used]).to(torch.int32)
            self._tables[side] = (
                table.view(n_major, len(used)),
                torch.tensor(used, dtype=torch.long, device=device),
            )
        return self._tables[side]


def submanifold_map(index: CoordIndex, kernel_size: int, dilation: int = 1) -> KernelMap:
    """Stride-1 map of a coordinate set onto itself (odd kernels): output row ``o`` reads ``x_o + d``."""
    if kernel_size % 2 == 0:
        raise ValueError(f"a stride-1 (submanifold) conv needs an odd kernel size, got {kernel_size}")
    offsets = kernel_offsets(kernel_size, dilation)
    n = index.num_rows
    k_total = offsets.shape[0]
    centre = k_total // 2  # the zero offset of an odd kernel; offsets k and K-1-k are mirror images
    half = [tuple(int(v) for v in offsets[k].tolist()) for k in range(centre)]
    # Output o reads x_o + d: pairs (o, n) with coords[n] = coords[o] + d, for the first half of offsets.
    j, o, nb = index.neighbour_pairs(half)
    counts = torch.bincount(j, minlength=centre).tolist() if centre else []
    outs, ins = torch.split(o, counts), torch.split(nb, counts)
    rows = torch.arange(n, device=index.keys.device)
    in_rows: list[Tensor] = [rows] * k_total
    out_rows: list[Tensor] = [rows] * k_total
    for k in range(centre):
        in_rows[k], out_rows[k] = ins[k], outs[k]
        # Mirror offset -d: output n reads x_n - d = x_o, so the same pairs swapped.
        in_rows[k_total - 1 - k], out_rows[k_total - 1 - k] = outs[k], ins[k]
    return KernelMap(in_rows, out_rows, n, n, identity=centre)


def strided_map(
    fine: CoordIndex, coarse: CoordIndex, kernel_size: int, stride: int, dilation: int = 1
) -> KernelMap:
    """Map of a stride-``s`` conv from the fine set (input) to the coarse set (output).

    Output ``q`` reads fine site ``s * q + d``; searched from the fine side, so ``coarse`` may be any set.
    """
    if stride < 2:
        raise ValueError(f"strided_map needs stride >= 2, got {stride}")
    offsets = kernel_offsets(kernel_size, dilation, device=fine.keys.device)
    coords = fine.packer.unpack(fine.keys)  # rows in original order
    rows = torch.arange(fine.num_rows, device=coords.device)
    if kernel_size == stride and dilation == 1:
        return _tiling_strided_map(fine, coarse, coords, rows, kernel_size)
    in_rows: list[Tensor] = []
    out_rows: list[Tensor] = []
    for k in range(offsets.shape[0]):
        shifted = coords[:, 1:] - offsets[k]
        aligned = (torch.remainder(shifted, stride) == 0).all(dim=1)
        query = torch.cat(
            [coords[aligned, :1], torch.div(shifted[aligned], stride, rounding_mode="floor")], 1
        )
        found_rows, found = coarse.find(query)
        in_rows.append(rows[aligned][found])
        out_rows.append(found_rows)
    return KernelMap(in_rows, out_rows, fine.num_rows, coarse.num_rows)


def _tiling_strided_map(
    fine: CoordIndex, coarse: CoordIndex, coords: Tensor, rows: Tensor, k: int
) -> KernelMap:
    """kernel == stride, dilation 1: the kernel tiles the grid, so each fine site has exactly one
    candidate (offset, coarse site); one lookup instead of one per offset."""
    start = -((k - 1) // 2)
    xyz = coords[:, 1:]
    d = start + torch.remainder(xyz - start, k)  # the one offset per axis with (x - d) divisible by k
    query = torch.cat([coords[:, :1], torch.div(xyz - d, k, rounding_mode="floor")], dim=1)
    found_rows, found = coarse.find(query)
    a = d[found] - start  # kernel index per axis, [0, k)
    kidx = (a[:, 0] * k + a[:, 1]) * k + a[:, 2]
    order = torch.sort(kidx, stable=True).indices
    counts = torch.bincount(kidx, minlength=k**3).tolist()
    in_rows = list(torch.split(rows[found][order], counts))
    out_rows = list(torch.split(found_rows[order], counts))
    return KernelMap(in_rows, out_rows, fine.num_rows, coarse.num_rows)


def downsample_coords(
    coords: Tensor, batch_size: int, stride: int, margin: int = 2, table_limit: int = 1 << 24
) -> tuple[Tensor, CoordIndex]:
    """Coarse coordinate set ``unique(floor(x / stride))`` per batch item, sorted, with its index.

    Returns (coords int64 [M, 4], CoordIndex of them).
    """
    coarse = coords.long().clone()
    coarse[:, 1:] = torch.div(coarse[:, 1:], stride, rounding_mode="floor")
    packer = KeyPacker(coarse, batch_size, margin)
    keys = torch.unique(packer.pack(coarse), sorted=True)
    return packer.unpack(keys), CoordIndex.from_sorted_keys(packer, keys, table_limit)
