"""Web Mercator (XYZ) tile math on mercantile, and north-up crops mosaicked from 256 px tiles.

Pixel convention: at zoom z the world is ``256 * 2**z`` pixels square; global pixel (px, py) counts from
the north-west corner (x east, y south) and pixel (i, j) of tile (x, y) covers global pixels
``[256 x + i, 256 x + i + 1) x [256 y + j, 256 y + j + 1)``.

The array functions (:func:`global_pixels`, :func:`crop_origins`, :func:`crop_tile_ranges`) are the same
formulas on numpy arrays, for planning builds of millions of crops; they give exactly what the per-point
functions give (tested against mercantile), including at rounding ties.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import cv2
import mercantile
import numpy as np

TILE_SIZE = 256
# mercantile's sphere radius, and half the EPSG:3857 extent (pi * 6378137), as mercantile uses it.
EARTH_RADIUS = 6378137.0
WEB_MERCATOR_HALF = math.pi * EARTH_RADIUS


def metres_per_pixel(lat: float, zoom: int, scale: int = 1) -> float:
    """Ground metres per pixel of a web map at ``lat`` (Google's 156543.03392 m/px at zoom 0)."""
    return 156543.03392 * math.cos(math.radians(lat)) / (2**zoom) / scale


def global_pixel(lat: float, lon: float, zoom: int) -> tuple[float, float]:
    """(lat, lon) -> fractional global pixel coordinates (px, py) at ``zoom``."""
    wx, wy = mercantile.xy(lon, lat)
    n = TILE_SIZE * 2**zoom
    return (wx + WEB_MERCATOR_HALF) / (2 * WEB_MERCATOR_HALF) * n, (WEB_MERCATOR_HALF - wy) / (
        2 * WEB_MERCATOR_HALF
    ) * n


def global_pixels(lat, lon, zoom: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`global_pixel` on arrays: mercantile.xy's formulas (``RE * radians(lon)``,
    ``RE * log(tan(pi / 4 + radians(lat) / 2))``, +-inf at the poles), then the same scaling."""
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    wx = EARTH_RADIUS * np.radians(lon)
    with np.errstate(invalid="ignore", divide="ignore"):
        wy = EARTH_RADIUS * np.log(np.tan((math.pi * 0.25) + (0.5 * np.radians(lat))))
    wy = np.where(lat <= -90, -np.inf, np.where(lat >= 90, np.inf, wy))
    n = TILE_SIZE * 2**zoom
    return (wx + WEB_MERCATOR_HALF) / (2 * WEB_MERCATOR_HALF) * n, (WEB_MERCATOR_HALF - wy) / (
        2 * WEB_MERCATOR_HALF
    ) * n


# a fractional pixel this close to .5 is recomputed point by point: numpy's log and tan may differ from the
# C library's (which mercantile uses) in the last bit, ~1e-8 px at zoom 20, and only a tie can feel that
TIE_TOLERANCE_PX = 1e-6


def crop_origins(lat, lon, zoom: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Global pixel (x0, y0) of the north-west corner of each ``size`` px crop centred on (lat, lon), as
    :func:`crop_centered` computes it (``round(px - size / 2)``, ties to even); int64 arrays.

    Raises ValueError when a position is not finite or lies at a pole."""
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    px, py = global_pixels(lat, lon, zoom)
    fx, fy = px - size / 2, py - size / 2
    bad = ~(np.isfinite(fx) & np.isfinite(fy))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{int(bad.sum())} positions have no web-map pixel (e.g. lat {lat.flat[i]}, "
                         f"lon {lon.flat[i]}): not finite, or at a pole")
    x0, y0 = np.round(fx), np.round(fy)
    near_tie = (np.abs(np.abs(fx - np.floor(fx)) - 0.5) < TIE_TOLERANCE_PX) | (
        np.abs(np.abs(fy - np.floor(fy)) - 0.5) < TIE_TOLERANCE_PX)
    for i in np.flatnonzero(near_tie.ravel()):
        sx, sy = global_pixel(float(lat.flat[i]), float(lon.flat[i]), zoom)
        x0.flat[i], y0.flat[i] = round(sx - size / 2), round(sy - size / 2)
    return x0.astype(np.int64), y0.astype(np.int64)


def crop_tile_ranges(x0: np.ndarray, y0: np.ndarray, size: int) -> tuple[np.ndarray, ...]:
    """The tiles a ``size`` px crop with north-west pixel (x0, y0) overlaps: inclusive tile index ranges
    (tx_first, ty_first, tx_last, ty_last), int64 arrays, as :func:`crop_centered` walks them."""
    x0 = np.asarray(x0, dtype=np.int64)
    y0 = np.asarray(y0, dtype=np.int64)
    return x0 // TILE_SIZE, y0 // TILE_SIZE, (x0 + size - 1) // TILE_SIZE, (y0 + size - 1) // TILE_SIZE


def tiles_covering(west: float, south: float, east: float, north: float, zoom: int) -> list[mercantile.Tile]:
    """Every tile at ``zoom`` that intersects a lon/lat box, row-major (north to south, west to east)."""
    tiles = list(mercantile.tiles(west, south, east, north, zooms=[zoom]))
    return sorted(tiles, key=lambda t: (t.y, t.x))


def tile_pixel_centres(tile: mercantile.Tile, size: int = TILE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """EPSG:3857 coordinates of a tile's pixel centres: ``wx`` [size] (columns), ``wy`` [size] (rows, N->S)."""
    b = mercantile.xy_bounds(tile)
    step_x = (b.right - b.left) / size
    step_y = (b.top - b.bottom) / size
    wx = b.left + (np.arange(size) + 0.5) * step_x
    wy = b.top - (np.arange(size) + 0.5) * step_y
    return wx, wy


TileReader = Callable[[mercantile.Tile], np.ndarray]


def crop_centered(lat: float, lon: float, zoom: int, size: int, read_tile: TileReader) -> np.ndarray:
    """A north-up ``size`` x ``size`` crop centred on (lat, lon), mosaicked across tile borders.

    ``read_tile(tile)`` returns the tile as an HxWx3 uint8 array (256 x 256). The point falls within half a
    pixel of the crop's centre (the crop starts at the nearest whole pixel). Returns [size, size, 3] uint8.
    """
    px, py = global_pixel(lat, lon, zoom)
    x0 = int(round(px - size / 2))
    y0 = int(round(py - size / 2))
    out = np.zeros((size, size, 3), dtype=np.uint8)
    for ty in range(math.floor(y0 / TILE_SIZE), math.floor((y0 + size - 1) / TILE_SIZE) + 1):
        for tx in range(math.floor(x0 / TILE_SIZE), math.floor((x0 + size - 1) / TILE_SIZE) + 1):
            img = read_tile(mercantile.Tile(tx, ty, zoom))
            # overlap of this tile with the crop, in global pixels
            gx0, gy0 = max(x0, tx * TILE_SIZE), max(y0, ty * TILE_SIZE)
            gx1, gy1 = min(x0 + size, (tx + 1) * TILE_SIZE), min(y0 + size, (ty + 1) * TILE_SIZE)
            out[gy0 - y0 : gy1 - y0, gx0 - x0 : gx1 - x0] = img[
                gy0 - ty * TILE_SIZE : gy1 - ty * TILE_SIZE, gx0 - tx * TILE_SIZE : gx1 - tx * TILE_SIZE
            ]
    return out


def local_tile_path(root: Path | str, tile: mercantile.Tile, ext: str = "png") -> Path:
    """Path of a tile in a ``{z}/{x}/{y}.png`` pyramid."""
    return Path(root) / str(tile.z) / str(tile.x) / f"{tile.y}.{ext}"


def local_tile_reader(root: Path | str) -> TileReader:
    """A :data:`TileReader` over a local ``{z}/{x}/{y}.png`` pyramid; a missing or corrupt tile is an error."""

    def read(tile: mercantile.Tile) -> np.ndarray:
        path = local_tile_path(root, tile)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: tile {tile.z}/{tile.x}/{tile.y} missing from the pyramid")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{path}: not a decodable image")
        if img.shape[:2] != (TILE_SIZE, TILE_SIZE):
            raise ValueError(f"{path}: tile is {img.shape[1]}x{img.shape[0]}, expected 256x256")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    return read

