"""The training tiles the hard-negative miner picks from, decoded and transformed in DataLoader workers.

The miner (:mod:`agplace.mining`) chooses each query's negatives among a cache of candidate tiles, whose
descriptors it refreshes every few thousand queries. Loading those candidates' tiles once per refresh,
in the worker processes of a persistent DataLoader, leaves the training step an index into memory: no
PNG is decoded and no tile cropped or resized in the main process, which spends its time in the forward
and backward passes. A negative that is not a candidate (the miner's random fills and near-ring draws)
goes through the same workers, in one batch with the others.

Exactness: a tile comes out of a worker as :meth:`TileDataset.tiles` would make it in the main process
(same transform, symmetry 0), and the random symmetry of each tile in a training batch is drawn in the
main process, one draw per tile in the order asked for (:meth:`TileDataset.turn`), as before; the
loader draws its workers' seed from a generator of its own. A run is therefore the same, number for
number, whether the tiles are loaded here or in the main process.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from .datasets import TileDataset
from .road_negatives import MinedTiles

__all__ = ["CandidateTiles"]


class _Plain(Dataset):
    """A TileDataset's tiles as they are (symmetry 0), with their index: what a worker hands back."""

    def __init__(self, tiles: TileDataset) -> None:
        self.tiles = tiles

    def __len__(self) -> int:
        return len(self.tiles)

    def __getitem__(self, i: int) -> tuple[int, dict[str, Tensor]]:
        return i, self.tiles.tiles(i, symmetry=0)


class _Wanted(Sampler[int]):
    """The indices of the next pass, set before each one (a persistent loader keeps its sampler)."""

    def __init__(self) -> None:
        self.indices: list[int] = []

    def __iter__(self) -> Iterator[int]:
        return iter(list(self.indices))

    def __len__(self) -> int:
        return len(self.indices)


def _collate(items: list[tuple[int, dict[str, Tensor]]]) -> tuple[list[int], dict[str, Tensor]]:
    maptypes = items[0][1].keys()
    return [i for i, _ in items], {m: torch.stack([t[m] for _, t in items]) for m in maptypes}


class CandidateTiles:
    """Transformed tiles of the miner's database (the training frames, and the road places of
    ``data.road_negatives``) held in memory, loaded by ``num_workers`` worker processes.

    Args:
        tiles: the miner's database tiles (:attr:`AGDataModule.mined_tiles`: a :class:`TileDataset` or
            :class:`~agplace.data.road_negatives.MinedTiles`); its ``augment`` decides whether
            :meth:`get` turns each tile by a random symmetry, as :meth:`TileDataset.tiles` does.
        num_workers: worker processes of the loader (kept alive between passes); 0 loads in this process.
        batch_size: tiles per worker batch.

    Memory: about ``len(held) x maptypes x 3 x size^2 x 4`` bytes (200 candidates at 64 px, two map types:
    20 MB; the paper's 1000 at 256 px: 1.6 GB), plus each worker's copy of the tile cache when
    ``data.cache_tiles`` is on.
    """

    def __init__(self, tiles: TileDataset | MinedTiles, num_workers: int = 0, batch_size: int = 32) -> None:
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.tiles = tiles
        self._wanted = _Wanted()
        # the loader's own generator: drawing the workers' base seed must not move the global RNG that the
        # symmetry draws and the rest of training read
        self._loader = DataLoader(_Plain(tiles), batch_size=batch_size, sampler=self._wanted,
                                  num_workers=num_workers, persistent_workers=num_workers > 0,
                                  collate_fn=_collate, generator=torch.Generator().manual_seed(0))
        self._held: dict[int, dict[str, Tensor]] = {}
        self.loaded = 0  # tiles loaded so far (counters for the benchmark and the tests)
        self.passes = 0

    def __contains__(self, i: int) -> bool:
        return int(i) in self._held

    def __len__(self) -> int:
        return len(self._held)

    def ensure(self, indices: Iterable[int]) -> None:
        """Load the tiles of ``indices`` that are not held yet, in one pass of the workers."""
        missing = sorted({int(i) for i in indices} - self._held.keys())
        if not missing:
            return
        self._wanted.indices = missing
        for got, batch in self._loader:
            for row, i in enumerate(got):
                self._held[i] = {m: t[row] for m, t in batch.items()}
        self.loaded += len(missing)
        self.passes += 1

    def retain(self, indices: Iterable[int]) -> None:
        """Hold exactly the tiles of ``indices``: drop the others, load the missing ones (a new candidate set)."""
        keep = {int(i) for i in indices}
        self._held = {i: t for i, t in self._held.items() if i in keep}
        self.ensure(keep)

    def get(self, indices: Tensor, device: torch.device | str = "cpu") -> dict[str, Tensor]:
        """Tiles of ``indices`` [N] as {maptype: [N, 3, h, w]} on ``device``, each under a random symmetry
        when the dataset augments (drawn here, in order, from the global RNG); missing ones are loaded first."""
        idx = [int(i) for i in indices.tolist()]
        self.ensure(idx)
        items = [self.tiles.turn(self._held[i]) for i in idx]
        return {m: torch.stack([it[m] for it in items]).to(device) for m in self.tiles.maptypes}

    def close(self) -> None:
        """Stop the worker processes and free the held tiles."""
        it = getattr(self._loader, "_iterator", None)
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()
        self._loader._iterator = None
        self._held = {}
