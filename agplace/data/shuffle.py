"""The training order and each training item's random draws, keyed on (seed, pass), for loaders with workers.

A DataLoader with ``shuffle=True`` draws each epoch's order from the global RNG, and the dataset's random
augmentation is drawn where the item is loaded: with workers, from each worker's own RNG, which persistent
workers carry from one epoch into the next. A resumed run starts new workers with new seeds, so its items
are not the uninterrupted run's, whatever the checkpoint restores. :class:`KeyedShuffle` instead gives
pass p over the data an order and one seed per item, both drawn from a generator seeded with (seed, p);
the item is loaded with its seed (:class:`agplace.data.datasets.TrainPairDataset`), so it is the same in
any worker. Its state is two integers (the seed and the number of passes begun), which the data module
keeps in checkpoints (:meth:`AGDataModule.state_dict`) and Lightning restores before it builds the
training loader. The same seed on every DDP rank gives every rank the same order, which Lightning's
distributed sampler wrapper splits among them.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler

__all__ = ["KeyedShuffle", "pass_seed"]


def pass_seed(seed: int, pass_index: int) -> int:
    """A 32-bit seed mixed from (seed, pass) by numpy's ``SeedSequence``: torch's CPU generator reads only
    the low 32 bits of a seed, so ``seed + pass`` or ``seed * 2**32 + pass`` would alias runs and passes."""
    return int(np.random.SeedSequence([int(seed) % 2**64, int(pass_index)]).generate_state(1, np.uint32)[0])


class KeyedShuffle(Sampler[tuple[int, int]]):
    """Yields ``(index, item_seed)`` for every index of ``range(n)``, in a random order; pass p (the p-th
    ``iter``) draws its order and its item seeds from ``pass_seed(seed, p)`` alone, so a sampler restored
    with :meth:`load_state_dict` continues with the pass the saved one would have begun next."""

    def __init__(self, n: int, seed: int, passes: int = 0) -> None:
        if n < 0 or passes < 0:
            raise ValueError(f"n and passes must be >= 0, got {n} and {passes}")
        self.n, self.seed, self.passes = int(n), int(seed), int(passes)

    def __len__(self) -> int:
        return self.n

    def order(self, pass_index: int) -> list[tuple[int, int]]:
        """Pass ``pass_index``'s ``(index, item_seed)`` pairs, without counting it."""
        g = torch.Generator().manual_seed(pass_seed(self.seed, pass_index))
        order = torch.randperm(self.n, generator=g)
        seeds = torch.randint(2**31 - 1, (self.n,), generator=g)
        return list(zip(order.tolist(), seeds.tolist()))

    def __iter__(self) -> Iterator[tuple[int, int]]:
        pairs = self.order(self.passes)  # counted when the pass begins, not when it is first read
        self.passes += 1
        return iter(pairs)

    def state_dict(self) -> dict[str, int]:
        return {"seed": self.seed, "passes": self.passes}

    def load_state_dict(self, state: dict) -> None:
        self.seed, self.passes = int(state["seed"]), int(state["passes"])
