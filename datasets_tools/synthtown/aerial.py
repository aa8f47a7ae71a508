"""Aerial imagery of the town as Web Mercator XYZ pyramids: ``satellite`` and ``roadmap`` styles.

The deepest zoom is ray-cast straight down (orthographic, north up), so a building's footprint in a
tile is exactly where the LiDAR sees its walls; shallower zooms are 2x2 area-averages of their children,
as a real tile pyramid is built.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import mercantile
import numpy as np

from agplace.common.files import atomic_write_bytes

from ..geodesy import MercatorFrame
from ..tiles import TILE_SIZE, local_tile_path, tiles_covering
from .materials import (
    MATERIAL_ID,
    MATERIALS,
    ROADMAP_BACKGROUND,
    ROADMAP_BUILDING_OUTLINE,
    ROADMAP_COLOURS,
    ROADMAP_ROAD_CASING,
)
from .mesh import Scene
from .nuisances import MisregistrationField, OffNadirView
from .shading import Lighting, shade

STYLES = ("satellite", "roadmap")
_CAMERA_Z = 500.0
_PAD = 3  # extra pixels rendered around a road-map tile so outlines are seamless across tiles
# road-map fill colour [material id] -> RGB uint8: the background unless the palette names the material
_ROADMAP_FILL = np.tile(np.array(ROADMAP_BACKGROUND, np.uint8), (len(MATERIALS), 1))
for _name, _colour in ROADMAP_COLOURS.items():
    _ROADMAP_FILL[MATERIAL_ID[_name]] = _colour


def tile_set(frame: MercatorFrame, centre_xy: tuple[float, float], half_extent: float,
             zooms: tuple[int, ...]) -> dict[int, list[mercantile.Tile]]:
    """The tiles of every zoom: all descendants of the shallowest zoom's tiles covering the area."""
    cx, cy = centre_xy
    lat0, lon0 = frame.to_latlon(cx - half_extent, cy - half_extent)
    lat1, lon1 = frame.to_latlon(cx + half_extent, cy + half_extent)
    base = tiles_covering(float(lon0), float(lat0), float(lon1), float(lat1), min(zooms))
    out = {}
    for z in sorted(zooms):
        tiles = base
        for _ in range(z - min(zooms)):
            tiles = [c for t in tiles for c in mercantile.children(t)]
        out[z] = sorted(tiles, key=lambda t: (t.y, t.x))
    return out


def _pixel_grid(tile: mercantile.Tile, frame: MercatorFrame, centre_xy, pad: int = 0):
    """Local-frame (x [n], y [n]) of a tile's pixel centres, with ``pad`` extra pixels on each side."""
    b = mercantile.xy_bounds(tile)
    step = (b.right - b.left) / TILE_SIZE
    idx = np.arange(-pad, TILE_SIZE + pad) + 0.5
    wx, wy = b.left + idx * step, b.top - idx * step
    x, _ = frame.from_web_mercator(wx, np.zeros_like(wx))
    _, y = frame.from_web_mercator(np.zeros_like(wy), wy)
    return x - centre_xy[0], y - centre_xy[1]


def _cast_down(scene: Scene, x: np.ndarray, y: np.ndarray, field: MisregistrationField | None = None,
               view: OffNadirView | None = None):
    """Rays through the pixel centres (x [n] by y [n], rows north -> south), straight down (an orthophoto),
    or with an off-nadir ``view`` along the satellite's line of sight to the ground point (an orthorectified
    off-nadir image); with a misregistration ``field`` each pixel shows the world where the field displaces
    it from (q - d(q)), so the imagery appears moved by d."""
    xx, yy = np.meshgrid(x, y)  # rows run north -> south
    if field is not None:
        dx, dy = field(xx, yy)
        xx, yy = xx - dx, yy - dy
    if view is not None:
        origins, dirs = view.rays(xx.ravel(), yy.ravel(), _CAMERA_Z)
        return origins, dirs, scene.cast(origins, dirs)
    origins = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, _CAMERA_Z)], 1)
    dirs = np.broadcast_to(np.array([0.0, 0.0, -1.0]), origins.shape)  # a read-only view, not N copies
    return origins, dirs, scene.cast(origins, dirs)


def render_satellite(scene: Scene, tile: mercantile.Tile, frame: MercatorFrame, centre_xy, light: Lighting,
                     seed: int, field: MisregistrationField | None = None,
                     view: OffNadirView | None = None) -> np.ndarray:
    """A 256 x 256 RGB uint8 orthophoto tile: lit, shadowed, textured, with sensor noise; displaced by a
    misregistration ``field`` and seen off nadir (``view``) when they are given
    (:mod:`datasets_tools.synthtown.nuisances`).

    Hits are gathered once by index and the image finished in place (same operations, fewer copies).
    """
    x, y = _pixel_grid(tile, frame, centre_xy)
    origins, dirs, hit = _cast_down(scene, x, y, field, view)
    img = np.tile(np.asarray(MATERIALS[MATERIAL_ID["field"]].colour) * 0.8, (len(origins), 1))
    hits = np.flatnonzero(hit["prim"] >= 0)
    d_hit = np.take(dirs, hits, axis=0)
    pts = np.take(origins, hits, axis=0)
    pts += d_hit * hit["t"][hits].astype(np.float64)[:, None]  # the float32 t widened once, exactly
    img[hits] = shade(scene, pts, np.take(hit["normal"], hits, axis=0), d_hit, hit["prim"][hits], light, seed)
    rng = np.random.default_rng([seed, 5, tile.z, tile.x, tile.y])
    img *= 0.95
    img += rng.normal(0.0, 0.015, img.shape)
    np.clip(img, 0, 1, out=img)
    img *= 255
    return np.round(img, out=img).astype(np.uint8).reshape(TILE_SIZE, TILE_SIZE, 3)


def render_roadmap(scene: Scene, tile: mercantile.Tile, frame: MercatorFrame, centre_xy,
                   field: MisregistrationField | None = None) -> np.ndarray:
    """A 256 x 256 RGB uint8 cartographic tile from the ground + buildings scene: flat fills, outlines;
    displaced by a misregistration ``field`` when one is given."""
    x, y = _pixel_grid(tile, frame, centre_xy, pad=_PAD)
    n = len(x)
    _, _, hit = _cast_down(scene, x, y, field)
    mat = np.where(hit["prim"] >= 0, scene.mesh.material[np.maximum(hit["prim"], 0)], 0).reshape(n, n)
    img = np.take(_ROADMAP_FILL, mat, axis=0)  # one lookup instead of a masked write per colour
    kernel = np.ones((5, 5), np.uint8)  # 2 px outlines (0.2 m at zoom 20)
    for names, colour in (({"asphalt", "marking"}, ROADMAP_ROAD_CASING),
                          ({"roof", "facade"}, ROADMAP_BUILDING_OUTLINE)):
        mask = np.isin(mat, [MATERIAL_ID[m] for m in names]).astype(np.uint8)
        edge = (mask > 0) & (cv2.erode(mask, kernel) == 0)
        img[edge] = colour
    return img[_PAD:-_PAD, _PAD:-_PAD].copy()


def build_parent_tile(root: Path, tile: mercantile.Tile,
                      children: dict[mercantile.Tile, np.ndarray] | None = None) -> None:
    """Write ``tile`` as the 2x2 area-average of its four children: those in ``children`` (BGR uint8
    [256, 256, 3], as a PNG of them decodes) as given, the others read from ``root``."""
    mosaic = np.empty((2 * TILE_SIZE, 2 * TILE_SIZE, 3), np.uint8)
    for c in mercantile.children(tile):
        img = (children or {}).get(c)
        if img is None:
            img = cv2.imread(str(local_tile_path(root, c)), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"{local_tile_path(root, c)}: child tile missing or unreadable")
        r, col = (c.y - 2 * tile.y), (c.x - 2 * tile.x)
        mosaic[r * TILE_SIZE:(r + 1) * TILE_SIZE, col * TILE_SIZE:(col + 1) * TILE_SIZE] = img
    small = cv2.resize(mosaic, (TILE_SIZE, TILE_SIZE), interpolation=cv2.INTER_AREA)
    path = local_tile_path(root, tile)
    ok, buf = cv2.imencode(".png", small)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def lower_zoom_levels(tiles: dict[int, list[mercantile.Tile]]) -> list[int]:
    """The zooms below the deepest, deepest first: each is built from the one above it."""
    return sorted(tiles, reverse=True)[1:]
