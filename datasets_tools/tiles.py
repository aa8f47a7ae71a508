"""Web Mercator (XYZ) tile math on mercantile, and north-up crops mosaicked from 256 px tiles.

Pixel convention: at zoom z the world is ``256 * 2**z`` pixels square; global pixel (px, py) counts from
the north-west corner (x east, y south) and pixel (i, j) of tile (x, y) covers global pixels
``[256 x + i, 256 x + i + 1) x [256 y + j, 256 y + j + 1)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import cv2
import mercantile
import numpy as np

TILE_SIZE = 256
# Half the EPSG:3857 extent (pi * 6378137), as mercantile uses it.
WEB_MERCATOR_HALF = math.pi * 6378137.0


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

