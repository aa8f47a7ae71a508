"""A grid database on the road network: the grid cells whose road map shows a road, each tile re-centred
on that road's centreline.

A vehicle localises on a road, and the map says where the roads are: a database for it needs no tile over
a block, a yard or a field, which no query can be at and which the model never saw in training (most of a
regular grid's tiles; ``docs/training.md``, "Why the grid database is hard"). The database is built from the
map alone, before any query is known: for each point of the lattice, the pixels of its road-map tile drawn
in the style's road colour are the road; their centreline (the ridge of the distance to the road's edge)
runs beside a vehicle's lane (``lanes`` puts the entries in the middle of each lane instead); the
centreline pixel nearest the point within the point's own lattice cell
(``stride`` metres square) is the database entry, and its tile is the stored tile's crop moved there
(:class:`agplace.data.manifest.GridTile` ``shift``). A cell without a road holds no entry; entries closer
than half a stride to one already kept (a road along a cell's edge, seen from both cells) are dropped.
With a ``spacing`` below the stride, the entries follow every centreline that far apart instead: a
database whose tiles are off a vehicle's position by its lane and at most about half the spacing, where
the lattice's are off by up to half the stride in both directions.

The road colour is the tile source's style, not a constant of the method: white (255, 255, 255) is the
minor-road fill of the OpenStreetMap standard style, of Google's default road map and of synthtown's road
map; give the style's own colour for another one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from .io import load_rgb
from .manifest import GridTile

ROAD_MAPTYPE = "roadmap"


@dataclass(frozen=True)
class RoadStyle:
    """How roads are drawn on the road map: a fill colour (RGB) and a per-channel tolerance (JPEG and
    resampling blur colours by a few levels), the narrowest road (metres) that counts and the widest one
    (how far a lane looks for its road's middle)."""

    colour: tuple[int, int, int] = (255, 255, 255)
    tolerance: int = 12
    min_width_m: float = 2.0
    max_width_m: float = 20.0

    def __post_init__(self) -> None:
        if len(self.colour) != 3 or any(not 0 <= int(c) <= 255 for c in self.colour):
            raise ValueError(f"road colour must be three values 0-255, got {self.colour}")
        if not 0 <= self.tolerance <= 255:
            raise ValueError(f"road colour tolerance must be 0-255, got {self.tolerance}")
        if not 0 <= self.min_width_m < self.max_width_m:
            raise ValueError(f"road widths must satisfy 0 <= narrowest < widest, got {self.min_width_m} and "
                             f"{self.max_width_m} m")


def road_mask(tile: np.ndarray, style: RoadStyle) -> np.ndarray:
    """[H, W] bool: the pixels of an RGB road-map tile [H, W, 3] drawn in the style's road colour."""
    rgb = np.asarray(tile)[:, :, :3].astype(np.int16)
    return (np.abs(rgb - np.asarray(style.colour, np.int16)) <= style.tolerance).all(axis=2)


def centreline(mask: np.ndarray, min_half_width_px: float) -> np.ndarray:
    """[H, W] bool: the ridge of the road's distance transform (each pixel as far from the road's edge as
    its 3 x 3 neighbours, at least ``min_half_width_px`` from it): the middle of each road, one to two
    pixels wide, and the middle of each junction."""
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    ridge = dist >= cv2.dilate(dist, np.ones((3, 3), np.uint8)) - 0.5
    return ridge & mask & (dist >= max(min_half_width_px, 1.0))


def lane_lines(mask: np.ndarray, min_half_width_px: float, max_half_width_px: float) -> np.ndarray:
    """[H, W] bool: the middle of each half of each road (a quarter of its width off the centreline, where
    the distance to the road's edge is half its largest value within ``max_half_width_px`` east and north): where a
    vehicle drives on a road of two lanes, in either direction."""
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    r = max(1, int(round(max_half_width_px)))
    local = cv2.dilate(dist, np.ones((2 * r + 1, 2 * r + 1), np.uint8))  # a square: separable, 100x a disc's speed
    return mask & (np.abs(dist - 0.5 * local) <= 0.5) & (local >= max(min_half_width_px, 1.0))


def centreline_shifts(tile: np.ndarray, window_px: int, style: RoadStyle, mpp: float,
                      lanes: bool = False) -> np.ndarray:
    """[P, 2] (right, down) pixels from the tile's centre to each road centreline pixel (``lanes``: each
    lane's middle, :func:`lane_lines`) within the centred ``window_px`` square, nearest the centre first;
    [0, 2] when no road runs through that window."""
    h, w = tile.shape[:2]
    mask, min_half = road_mask(tile, style), 0.5 * style.min_width_m / mpp
    line = lane_lines(mask, min_half, 0.5 * style.max_width_m / mpp) if lanes else centreline(mask, min_half)
    half = window_px // 2
    cy, cx = h // 2, w // 2
    y0, x0 = max(0, cy - half), max(0, cx - half)
    ys, xs = np.nonzero(line[y0:cy + half + 1, x0:cx + half + 1])
    d = np.stack([xs + x0 - cx, ys + y0 - cy], axis=1).astype(np.int64)
    return d[np.argsort(d[:, 0] ** 2 + d[:, 1] ** 2, kind="stable")]


def road_grid(points: Sequence[GridTile], stride_m: float, mpp: float, tile_px: int, crop_px: int,
              style: RoadStyle = RoadStyle(), spacing_m: float | None = None, lanes: bool = False,
              progress: bool = False) -> list[GridTile]:
    """The road entries of ``points`` (a lattice ``stride_m`` metres apart, with road-map tiles of ``tile_px``
    pixels at ``mpp`` metres per pixel), each at a road centreline pixel (``lanes``: a lane's middle, on
    either side) with the crop's shift there (:class:`GridTile` ``shift``, ``xy`` moved with it).

    ``spacing_m`` None (or the stride): one entry per cell that holds a road, at the centreline pixel nearest
    the lattice point, dropping those within half a stride of one kept before. A smaller spacing: entries
    along every centreline at least ``spacing_m`` apart (each pixel nearest its cell's point first), so that
    every place on a road has an entry within about half the spacing of the centreline.

    Raises ValueError when a ``crop_px`` crop moved anywhere in a cell would leave the tile (build larger
    tiles or use a smaller stride), or when a point has no road-map tile."""
    window = int(round(stride_m / mpp))
    reach = (tile_px - crop_px) // 2
    if window // 2 > reach:
        raise ValueError(f"a road grid at {stride_m:g} m moves a {crop_px} px crop up to {window // 2} px off "
                         f"its {tile_px} px tile's centre, which holds {reach} px: build tiles of at least "
                         f"{crop_px + 2 * (window // 2)} px (datasets_tools build --size) or use a smaller stride")
    if spacing_m is not None and not 0 < spacing_m <= stride_m:
        raise ValueError(f"road entry spacing must be in (0, {stride_m:g}] m (the stride), got {spacing_m:g}")
    per_cell = spacing_m is None or spacing_m >= stride_m
    owner, shifts = [], []  # per candidate: its lattice point, its (right, down) shift
    for i, p in enumerate(tqdm(points, desc="road grid", disable=not progress, leave=False)):
        if ROAD_MAPTYPE not in p.tiles:
            raise ValueError(f"grid point {p.id} (line {p.line}): no {ROAD_MAPTYPE} tile to find roads on")
        d = centreline_shifts(load_rgb(p.tiles[ROAD_MAPTYPE]), window, style, mpp, lanes)
        d = d[:1] if per_cell else d
        owner += [i] * len(d)
        shifts.append(d)
    if not owner:
        return []
    shift = np.concatenate(shifts)
    base = np.array([points[i].xy for i in owner], np.float64)
    xy = base + np.stack([shift[:, 0], -shift[:, 1]], axis=1) * mpp  # right is east, down is south
    return [replace(points[owner[k]], xy=(float(xy[k, 0]), float(xy[k, 1])),
                    shift=(int(shift[k, 0]), int(shift[k, 1])))
            for k in thin(xy, 0.5 * stride_m if per_cell else spacing_m)]


def thin(xy: np.ndarray, min_gap_m: float) -> list[int]:
    """The indices of the points ``xy`` [N, 2] kept, in order, when each one closer than ``min_gap_m`` to a
    point kept before it is dropped."""
    if len(xy) < 2:
        return list(range(len(xy)))
    tree = cKDTree(xy)
    dropped = np.zeros(len(xy), bool)
    for i in range(len(xy)):
        if dropped[i]:
            continue
        for j in tree.query_ball_point(xy[i], min_gap_m - 1e-9):
            if j > i:
                dropped[j] = True
    return [int(i) for i in np.flatnonzero(~dropped)]
