"""Recall against offset: how far off a tile's centre a model still recognises the place.

The paper's protocol centres every database tile on its query; a deployed database (a grid) holds tiles
whose centres lie metres away. For each offset d, every query's own tile is cut d metres off the query's
position (:class:`agplace.data.TileDataset` ``shifts``: the crop moved across the stored tile, which is
larger than the crop), each query in its own direction, drawn once from a seeded generator so that every
d uses the same directions; the database entry is placed where its crop is centred. R@1 at the main
threshold against that database is the curve's point at d: with d = 0 it is the frames database itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import DataLoader

from agplace.data import TileDataset, collate
from agplace.retrieval.index import DescriptorIndex
from agplace.retrieval.metrics import recall_table_from_index

from .extract import aerial_descriptors, fuse_aerial

DIRECTION_SEED = 0


@dataclass(frozen=True)
class OffsetTile:
    """A database entry of the offset curve: the tiles of a frame, with the position of the cut crop."""

    xy: tuple[float, float]
    tiles: dict[str, Path]


def max_offset_m(tile_size: int, crop: int, mpp: float) -> float:
    """The largest offset (metres) by which a ``crop`` px window can be moved in any direction and stay
    inside a ``tile_size`` px tile (neither axis of the move exceeds its length)."""
    return (tile_size - crop) // 2 * mpp


def offset_database(queries: list, offset_m: float, mpp: float,
                    seed: int = DIRECTION_SEED) -> tuple[list[OffsetTile], list[tuple[int, int]]]:
    """(database entries [Nq], crop shifts [Nq] in (right, down) tile pixels) with each query's own tile cut
    ``offset_m`` metres off its position, in a direction per query from ``seed``."""
    angle = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, len(queries))
    right = np.rint(offset_m * np.cos(angle) / mpp).astype(int)
    down = np.rint(-offset_m * np.sin(angle) / mpp).astype(int)
    items, shifts = [], []
    for q, dx, dy in zip(queries, right, down):
        items.append(OffsetTile((q.xy[0] + dx * mpp, q.xy[1] - dy * mpp), q.tiles))
        shifts.append((int(dx), int(dy)))
    return items, shifts


def offset_curve(module, dm, queries: list, ground: np.ndarray, sets: dict[str, tuple[str, ...]],
                 offsets_m: list[float], thresholds: list[float], symmetries: tuple[int, ...],
                 index_args: dict, progress: bool, log, own_aerial: dict | None = None) -> dict:
    """{"offsets_m", "R@1": {label: [...]}, "skipped_m", ...}: per label of ``sets`` (label -> map types
    fused), R@1 at the largest threshold of ``ground`` [Nq, C] (the queries' descriptors) against their own
    tiles cut each offset off their positions. Offsets the stored tiles cannot hold are skipped and listed.
    ``own_aerial`` ({maptype: descriptors} of the queries' own tiles, in query order, as
    :func:`aerial_descriptors` gives them: the frames database's) serves the 0 m point, whose crops are those
    tiles' own, instead of extracting them again."""
    meta = dm.dataset.meta
    mpp, size, crop = float(meta["metres_per_pixel"]), int(meta["size_px"]), int(dm.tile_tf.crop)
    limit = max_offset_m(size, crop, mpp)
    skipped = [d for d in offsets_m if d > limit + 1e-9]
    if skipped:
        listed = ", ".join(f"{d:g}" for d in skipped)
        log(f"offset curve: {listed} m skipped: {size} px tiles hold a {crop} px crop at most {limit:.2f} m "
            "off their centre (build with a larger --size)")
    needed = sorted({m for types in sets.values() for m in types})
    q_xy = np.array([q.xy for q in queries], np.float64)
    done, recall = [], {label: [] for label in sets}
    for d in (d for d in offsets_m if d <= limit + 1e-9):
        items, shifts = offset_database(queries, d, mpp)
        if d == 0 and own_aerial is not None and all(m in own_aerial for m in needed):
            aerial = own_aerial
        else:
            loader = DataLoader(TileDataset(items, needed, dm.tile_tf, shifts=shifts),
                                batch_size=dm.hparams.eval_batch_size, shuffle=False, collate_fn=collate,
                                num_workers=dm.hparams.num_workers)
            aerial = aerial_descriptors(module, loader, needed, progress, desc=f"aerial (offset {d:g} m)",
                                        symmetries=symmetries)
        d_xy = np.array([it.xy for it in items])
        for label, types in sets.items():
            db = DescriptorIndex(fuse_aerial(module, aerial, types), **index_args)
            tab = recall_table_from_index(ground, db, q_xy, d_xy, ks=(1,), thresholds=thresholds)
            recall[label].append(tab.results[max(thresholds)].recall[1])
        done.append(d)
    return {"offsets_m": done, "R@1": recall, "threshold_m": max(thresholds), "skipped_m": skipped,
            "direction_seed": DIRECTION_SEED, "max_offset_m": round(limit, 3)}


def curve_line(curve: dict) -> str:
    """The curve as text lines of the report: one per label."""
    listed = ", ".join(f"{d:g}" for d in curve["skipped_m"])
    skipped = f"; skipped, tiles too small: {listed} m" if listed else ""
    lines = [(f"R@1 against the query-to-tile offset ({curve['drop']}, positives within "
              f"{curve['threshold_m']:g} m; each query's own tile cut that far off its position{skipped})")]
    for label, rec in curve["R@1"].items():
        points = ", ".join(f"{d:g} m: {r:.1f}" for d, r in zip(curve["offsets_m"], rec))
        lines.append(f"  {label:<10} {points}")
    return "\n".join(lines)
