"""Collision-free 64-bit keys for integer voxel coordinates, and sorted-key lookups.

A coordinate (b, x, y, z) is packed as a mixed-radix number: the batch index is the most significant
digit, then x, y, z measured from the minimum corner of *their own batch item* (so items far apart, e.g.
scans at different UTM positions, do not widen each other's box), padded by a margin on every side.
Inside the padded box the packing is a bijection, so keys never collide; the total key space is checked
to fit in 63 bits with Python integers before anything is packed. Because packing is linear, the key of
``c + d`` is ``key(c) + delta(d)`` for any offset with ``|d| <= margin``: the submanifold kernel map
needs one integer add per offset instead of re-packing.
"""

from __future__ import annotations

import torch
from torch import Tensor

_KEY_LIMIT = 2**63 - 1
_LOOKUP_CHUNK = 1 << 20  # queries resolved in one batched lookup (bounds the int64 temporaries to 8 MiB)


class KeyPacker:
    """Packs (batch, x, y, z) int64 coordinates into unique int64 keys.

    Args:
        coords: int [N, 4] (batch, x, y, z), the set whose bounding boxes define the packing.
        batch_size: number of batch items B (items may have no rows).
        margin: voxels of padding around each item's box; offsets up to this size stay collision-free.
    """

    def __init__(self, coords: Tensor, batch_size: int, margin: int = 0) -> None:
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(
                f"coordinates must be int [N, 4] (batch, x, y, z), got shape {tuple(coords.shape)}"
            )
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        coords = coords.long()
        device = coords.device
        self.batch_size = int(batch_size)
        self.margin = int(margin)
        xyz = coords[:, 1:]
        batch = coords[:, 0]
        if coords.shape[0] and (int(batch.min()) < 0 or int(batch.max()) >= batch_size):
            raise ValueError(
                f"batch indices must lie in [0, {batch_size}), got [{int(batch.min())}, {int(batch.max())}]"
            )
        # Per-item minimum corner; an item without rows keeps 0.
        big = torch.iinfo(torch.int64).max
        mins = torch.full((batch_size, 3), big, dtype=torch.long, device=device)
        mins.scatter_reduce_(0, batch[:, None].expand(-1, 3), xyz, reduce="amin", include_self=True)
        mins = torch.where(mins == big, torch.zeros_like(mins), mins)
        self.mins = mins - self.margin  # [B, 3]; local coordinate = xyz - mins[b] >= margin
        if coords.shape[0]:
            extent = (xyz - self.mins[batch]).max(dim=0).values + self.margin + 1  # [3]
            radix = [int(v) for v in extent.tolist()]
        else:
            radix = [2 * self.margin + 1] * 3
        space = self.batch_size * radix[0] * radix[1] * radix[2]
        if space > _KEY_LIMIT:
            raise ValueError(
                f"coordinate extent per batch item {radix} x {self.batch_size} items needs "
                f"{space.bit_length()} bits, more than a 63-bit key: use a coarser voxel size or split "
                "the batch"
            )
        self.space = space  # number of distinct keys: keys lie in [0, space)
        self.radix = torch.tensor(radix, dtype=torch.long, device=device)
        # key = ((b * Rx + lx) * Ry + ly) * Rz + lz
        self.weights = torch.tensor(
            [radix[0] * radix[1] * radix[2], radix[1] * radix[2], radix[2], 1],
            dtype=torch.long,
            device=device,
        )

    def pack(self, coords: Tensor) -> Tensor:
        """Keys of coordinates known to lie inside the packed boxes (e.g. the packer's own set). int64 [N]."""
        coords = coords.long()
        return self.pack_split(coords[:, 0], coords[:, 1:])

    def pack_split(self, batch: Tensor, xyz: Tensor) -> Tensor:
        """:meth:`pack` of batch indices int64 [N] and spatial coordinates int64 [N, 3] held apart (a
        caller with both saves building the [N, 4] tensor). int64 [N]."""
        local = xyz - self.mins[batch]
        return batch * self.weights[0] + (local * self.weights[1:]).sum(dim=1)

    def pack_checked(self, coords: Tensor) -> tuple[Tensor, Tensor]:
        """Keys of arbitrary query coordinates and a bool [N] mask of those inside the boxes.

        A query outside the boxes cannot equal any packed coordinate; its key is set to -1.
        """
        coords = coords.long()
        batch = coords[:, 0]
        inside_b = (batch >= 0) & (batch < self.batch_size)
        safe_b = torch.where(inside_b, batch, torch.zeros_like(batch))
        local = coords[:, 1:] - self.mins[safe_b]
        inside = inside_b & ((local >= 0) & (local < self.radix)).all(dim=1)
        keys = safe_b * self.weights[0] + (local * self.weights[1:]).sum(dim=1)
        return torch.where(inside, keys, torch.full_like(keys, -1)), inside

    def unpack(self, keys: Tensor) -> Tensor:
        """Inverse of :meth:`pack`: int64 [N] keys to int64 [N, 4] coordinates."""
        keys = keys.long()
        batch = torch.div(keys, self.weights[0], rounding_mode="floor")
        rest = keys - batch * self.weights[0]
        lx = torch.div(rest, self.weights[1], rounding_mode="floor")
        rest = rest - lx * self.weights[1]
        ly = torch.div(rest, self.weights[2], rounding_mode="floor")
        lz = rest - ly * self.weights[2]
        xyz = torch.stack([lx, ly, lz], dim=1) + self.mins[batch]
        return torch.cat([batch[:, None], xyz], dim=1)

    def delta(self, offset: tuple[int, int, int]) -> int:
        """Key difference of a spatial offset; valid for ``max |offset| <= margin``."""
        if max(abs(o) for o in offset) > self.margin:
            raise ValueError(f"offset {offset} exceeds the packing margin {self.margin}")
        w = self.weights.tolist()
        return offset[0] * w[1] + offset[1] * w[2] + offset[2] * w[3]


class CoordIndex:
    """Finds rows of one unique coordinate set by key.

    Two equivalent lookups: a direct-address table (``table[key] = row``, int32) when the packed key space
    has at most ``table_limit`` entries (one gather per query, the fast path for local scans), otherwise
    binary search in the sorted keys with ``torch.searchsorted`` (any extent, e.g. city-scale clouds).

    Args:
        coords: int [N, 4] unique (batch, x, y, z).
        batch_size: number of batch items.
        margin: packing margin (see :class:`KeyPacker`).
        table_limit: largest key space for the direct table (entries, 4 bytes each); 0 disables it.
    """

    def __init__(self, coords: Tensor, batch_size: int, margin: int = 2, table_limit: int = 1 << 24) -> None:
        packer = KeyPacker(coords, batch_size, margin)
        keys = packer.pack(coords)
        sorted_keys, perm = torch.sort(keys)
        if sorted_keys.numel() > 1:
            dup = sorted_keys[1:] == sorted_keys[:-1]
            if bool(dup.any()):
                raise ValueError(
                    f"sparse tensor coordinates contain {int(dup.sum())} duplicate rows; merge them first "
                    "(voxelize does)"
                )
        self._init(packer, keys, sorted_keys, perm, table_limit)

    def _init(
        self, packer: KeyPacker, keys: Tensor, sorted_keys: Tensor, perm: Tensor, table_limit: int
    ) -> None:
        self.packer = packer
        self.keys = keys  # [N] in row order
        self.sorted_keys = sorted_keys
        self.perm = perm
        self.table_limit = table_limit
        self._table: Tensor | None = None

    @classmethod
    def from_sorted_keys(
        cls, packer: KeyPacker, sorted_keys: Tensor, table_limit: int = 1 << 24
    ) -> CoordIndex:
        """Index of a set whose rows are already in ascending, unique key order (e.g. ``torch.unique``)."""
        index = cls.__new__(cls)
        perm = torch.arange(sorted_keys.numel(), device=sorted_keys.device)
        index._init(packer, sorted_keys, sorted_keys, perm, table_limit)
        return index

    @property
    def num_rows(self) -> int:
        return int(self.keys.numel())

    @property
    def uses_table(self) -> bool:
        return self.packer.space <= self.table_limit and self.num_rows < 2**31

    def release_table(self) -> None:
        """Frees the direct table (it is rebuilt on the next lookup); the manager calls this after a map
        is built, so a table the size of the bounding box does not outlive the lookups that need it."""
        self._table = None

    def _lookup_table(self) -> Tensor:
        if self._table is None:
            table = torch.full((self.packer.space,), -1, dtype=torch.int32, device=self.keys.device)
            table[self.keys] = torch.arange(self.num_rows, dtype=torch.int32, device=self.keys.device)
            self._table = table
        return self._table

    def find_keys(self, query: Tensor, in_range: bool = False) -> tuple[Tensor, Tensor]:
        """Rows whose key equals each query key: (row int64 [M'] of the found queries, found bool [M]).

        Query keys outside ``[0, space)`` (e.g. the -1 of :meth:`KeyPacker.pack_checked`) match nothing;
        ``in_range=True`` promises there are none (key shifts within the margin) and skips that check.
        """
        if self.num_rows == 0 or query.numel() == 0:
            return query.new_zeros(0), torch.zeros(query.shape, dtype=torch.bool, device=query.device)
        if self.uses_table:
            if in_range:
                rows = self._lookup_table().index_select(0, query)
                found = rows >= 0
            else:
                valid = (query >= 0) & (query < self.packer.space)
                rows = self._lookup_table().index_select(
                    0, torch.where(valid, query, torch.zeros_like(query))
                )
                found = valid & (rows >= 0)
            return rows[found].long(), found
        pos = torch.searchsorted(self.sorted_keys, query)
        pos = pos.clamp_(max=self.num_rows - 1)
        found = self.sorted_keys[pos] == query
        return self.perm[pos[found]], found

    def find(self, coords: Tensor) -> tuple[Tensor, Tensor]:
        """Rows of arbitrary query coordinates [M, 4]: (rows of the found ones, found mask [M])."""
        keys, _ = self.packer.pack_checked(coords)  # outside queries get key -1, which matches nothing
        return self.find_keys(keys)

    def neighbours(self, offset: tuple[int, int, int]) -> tuple[Tensor, Tensor]:
        """Pairs of rows (r, n) with ``coords[n] = coords[r] + offset`` (same batch item): int64 [M] each."""
        _, r, n = self.neighbour_pairs([offset])
        return r, n

    def neighbour_pairs(self, offsets: list[tuple[int, int, int]]) -> tuple[Tensor, Tensor, Tensor]:
        """Every (offset j, row r, row n) with ``coords[n] = coords[r] + offsets[j]``, grouped by ascending j.

        Offsets within the margin are resolved together by key shifts (one [J, N] lookup per chunk of
        offsets); wider ones by explicit coordinate queries. Returns three int64 [M] tensors.
        """
        device = self.keys.device
        n_rows = self.num_rows
        near = [j for j, d in enumerate(offsets) if max(abs(v) for v in d) <= self.packer.margin]
        far = [j for j, d in enumerate(offsets) if max(abs(v) for v in d) > self.packer.margin]
        parts: list[tuple[Tensor, Tensor, Tensor]] = []
        step = max(1, _LOOKUP_CHUNK // max(1, n_rows))
        for c in range(0, len(near), step):
            js = near[c : c + step]
            deltas = torch.tensor(
                [self.packer.delta(offsets[j]) for j in js], dtype=torch.long, device=device
            )
            base = self.keys if self.uses_table else self.sorted_keys
            query = (base[None, :] + deltas[:, None]).reshape(-1)
            rows, found = self.find_keys(query, in_range=True)
            del query
            jj, rr = found.view(len(js), n_rows).nonzero(as_tuple=True)
            if not self.uses_table:
                rr = self.perm[rr]  # queries were in sorted-key order
            parts.append((torch.tensor(js, dtype=torch.long, device=device)[jj], rr, rows))
        if far:
            coords = self.packer.unpack(self.keys)
            arange = torch.arange(n_rows, device=device)
            for j in far:
                query = coords.clone()
                query[:, 1:] += torch.tensor(offsets[j], dtype=torch.long, device=device)
                rows, found = self.find(query)
                parts.append((torch.full_like(rows, j), arange[found], rows))
        if not parts:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty, empty
        j_all, r_all, n_all = (torch.cat(t) for t in zip(*parts))
        if far and near:  # group by offset again
            order = torch.sort(j_all, stable=True).indices
            j_all, r_all, n_all = j_all[order], r_all[order], n_all[order]
        return j_all, r_all, n_all
