"""Places along the town's roads as hard-negative candidates (``data.road_negatives``).

Why: the hard-negative miner (:mod:`agplace.mining`) draws its candidates from the training frames' tiles,
a few kilometres of drives. A database of the whole town's roads (``eval.py --grid-on-roads``) holds
thousands of road places that no training frame passes; on it a few tiles are the first answer for many
queries (docs/training.md, "A database on the road network"), and training never asked the model to rank
those tiles below the query's own. The map is at hand before any query (it is the database): its road
places, taken from the dataset's grid database the way the road database takes them
(:func:`agplace.data.road_grid.road_grid`), join the miner's database beside the training frames, so the
negatives it mines are the road places the model confuses with the query, wherever they are in the town.
Places within ``margin`` metres of a validation or test frame are left out: no tile of a place the model is
judged on is seen in training.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .datasets import TileDataset
from .manifest import AGDataset, DatasetError, GridTile, grid_negative_points, load_grid
from .road_grid import ROAD_MAPTYPE, RoadStyle, road_grid

__all__ = ["MinedTiles", "road_negative_points"]


def road_negative_points(dataset: AGDataset, maptypes: Sequence[str], crop_px: int, spacing_m: float,
                         held_out: list, margin: float, style: RoadStyle | None = None,
                         progress: bool = False) -> list[GridTile]:
    """The road places of ``dataset``'s grid database (entries along every road centreline ``spacing_m``
    apart, each with the crop's shift onto the road; :func:`agplace.data.road_grid.road_grid` at the grid's
    own stride) farther than ``margin`` metres from every frame of ``held_out``.

    Raises :class:`DatasetError` naming meta.json when the dataset has no grid, no road-map tiles, tiles too
    small for the stride, or no road place outside the margin."""
    meta_path = dataset.root / "meta.json"
    types = list(maptypes) + ([ROAD_MAPTYPE] if ROAD_MAPTYPE not in maptypes else [])
    grid_meta = dataset.meta.get("grid") or {}
    try:
        grid = load_grid(dataset, types)
        stride = float(grid_meta["stride_m"])
        if not 0 < spacing_m <= stride:
            raise ValueError(f"data.road_negatives is a spacing in (0, {stride:g}] m (the grid's stride), got "
                             f"{spacing_m:g}")
        roads = road_grid(grid, stride, float(dataset.meta["metres_per_pixel"]), int(dataset.meta["size_px"]),
                          int(crop_px), style or RoadStyle(), spacing_m, progress=progress)
    except (DatasetError, ValueError, KeyError) as e:
        raise DatasetError(f"{meta_path}: data.road_negatives: {e}") from None
    kept = grid_negative_points(roads, held_out, margin)
    if not kept:
        raise DatasetError(f"{meta_path}: data.road_negatives: none of the {len(roads)} road places lies farther "
                           f"than {margin:g} m from every validation and test frame")
    # each keeps only the selected map types' tiles (the road map was read to find the roads)
    return [GridTile(p.id, p.xy, {m: p.tiles[m] for m in maptypes}, p.line, p.shift) for p in kept]


class MinedTiles:
    """The miner's database tiles: the training frames' (indices ``0 .. len(frames) - 1``), then extra
    places' (the rest), behind the :class:`TileDataset` interface the miner's loader reads (``tiles``,
    ``turn``, ``maptypes``, ``augment``, ``len``). Each part keeps its own transform and cache."""

    def __init__(self, frames: TileDataset, extra: TileDataset) -> None:
        if list(frames.maptypes) != list(extra.maptypes):
            raise ValueError(f"the frames' map types {frames.maptypes} and the extra places' {extra.maptypes} differ")
        self.frames, self.extra = frames, extra
        self.maptypes = list(frames.maptypes)
        self.augment = frames.augment

    def __len__(self) -> int:
        return len(self.frames) + len(self.extra)

    def tiles(self, i: int, symmetry: int | None = None) -> dict[str, torch.Tensor]:
        """Item ``i``'s tiles {maptype: [3, h, w]}, centred (a negative is never cut off its centre)."""
        n = len(self.frames)
        if not 0 <= i < len(self):
            raise IndexError(f"mined tile {i} of {len(self)}")
        return self.frames.tiles(i, symmetry) if i < n else self.extra.tiles(i - n, symmetry)

    def turn(self, tiles: dict[str, torch.Tensor], symmetry: int | None = None) -> dict[str, torch.Tensor]:
        return self.frames.turn(tiles, symmetry)

    @staticmethod
    def positions(frames_xy: np.ndarray, extra: Sequence[GridTile]) -> np.ndarray:
        """[N + E, 2] float64: the frames' positions, then the extra places'."""
        extra_xy = np.array([p.xy for p in extra], np.float64).reshape(-1, 2)
        return np.concatenate([np.asarray(frames_xy, np.float64).reshape(-1, 2), extra_xy])
