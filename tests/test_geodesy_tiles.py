"""Geodesy (KITTI-360 scaled Mercator, OXTS poses) and tile math against mercantile and hand values."""

from __future__ import annotations

import math

import mercantile
import numpy as np
import pytest

from datasets_tools.geodesy import (
    KITTI360_FRAME,
    KITTI360_ORIGIN_LAT,
    KITTI360_ORIGIN_LON,
    oxts_to_pose,
    pose_to_oxts,
)
from datasets_tools.tiles import (
    TILE_SIZE,
    crop_centered,
    global_pixel,
    metres_per_pixel,
    tile_pixel_centres,
    tiles_covering,
)


def test_kitti_frame_origin_and_hand_value():
    x, y = KITTI360_FRAME.to_xy(KITTI360_ORIGIN_LAT, KITTI360_ORIGIN_LON)
    assert abs(x) < 1e-6 and abs(y) < 1e-6
    # 0.001 deg of longitude at the origin: cos(48.9843445 deg) * 6378137 m * 0.001 * pi / 180
    #   = 0.656265 * 111.3195 m = 73.0551 m
    x, y = KITTI360_FRAME.to_xy(KITTI360_ORIGIN_LAT, KITTI360_ORIGIN_LON + 0.001)
    assert x == pytest.approx(73.0551, abs=1e-3) and abs(y) < 1e-6


def test_latlon_round_trip_and_web_mercator_relation():
    rng = np.random.default_rng(0)
    lat = rng.uniform(48.9, 49.1, 50)
    lon = rng.uniform(8.3, 8.5, 50)
    x, y = KITTI360_FRAME.to_xy(lat, lon)
    lat2, lon2 = KITTI360_FRAME.to_latlon(x, y)
    np.testing.assert_allclose(lat2, lat, atol=1e-11)
    np.testing.assert_allclose(lon2, lon, atol=1e-11)
    wx, wy = np.array([mercantile.xy(a, b) for a, b in zip(lon, lat)]).T
    fx, fy = KITTI360_FRAME.from_web_mercator(wx, wy)
    np.testing.assert_allclose(fx, x, atol=1e-6)
    np.testing.assert_allclose(fy, y, atol=1e-6)


def test_oxts_pose_round_trip():
    pose = oxts_to_pose(49.0, 8.41, 117.3, 0.01, -0.02, 2.5)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    back = pose_to_oxts(pose)
    np.testing.assert_allclose(back, (49.0, 8.41, 117.3, 0.01, -0.02, 2.5), atol=1e-10)


def test_metres_per_pixel_hand_values():
    assert metres_per_pixel(0.0, 0) == pytest.approx(156543.03392)
    assert metres_per_pixel(60.0, 20) == pytest.approx(156543.03392 * 0.5 / 2**20)
    assert metres_per_pixel(60.0, 20, scale=2) == pytest.approx(156543.03392 * 0.25 / 2**20)


def test_tiles_agree_with_mercantile():
    rng = np.random.default_rng(1)
    for lat, lon, z in zip(rng.uniform(-70, 70, 20), rng.uniform(-179, 179, 20), rng.integers(1, 21, 20)):
        px, py = global_pixel(lat, lon, int(z))
        t = mercantile.tile(lon, lat, int(z))
        assert (math.floor(px / TILE_SIZE), math.floor(py / TILE_SIZE)) == (t.x, t.y)
        wx, wy = tile_pixel_centres(t)
        b = mercantile.xy_bounds(t)
        step = (b.right - b.left) / TILE_SIZE
        assert wx[0] == pytest.approx(b.left + step / 2) and wy[-1] == pytest.approx(b.bottom + step / 2)
    tiles = tiles_covering(8.41, 48.99, 8.42, 49.0, 18)
    assert set(tiles) == set(mercantile.tiles(8.41, 48.99, 8.42, 49.0, zooms=[18]))
    assert tiles == sorted(tiles, key=lambda t: (t.y, t.x))


def test_crop_straddling_four_tiles():
    """A crop centred on a tile corner takes one quadrant from each of the four tiles around it."""
    z = 20
    corner = mercantile.Tile(549000, 358000, z)
    lon, lat = mercantile.ul(corner)  # the north-west corner of this tile = shared by four tiles

    def read(t: mercantile.Tile) -> np.ndarray:  # each tile a distinct gradient pattern
        img = np.zeros((TILE_SIZE, TILE_SIZE, 3), np.uint8)
        img[..., 0] = (t.x - corner.x + 1) * 60
        img[..., 1] = (t.y - corner.y + 1) * 60
        img[..., 2] = np.arange(TILE_SIZE)[None, :]
        return img

    crop = crop_centered(lat, lon, z, 64, read)
    assert crop.shape == (64, 64, 3)
    assert (crop[:32, :32, 0] == 0).all() and (crop[:32, :32, 1] == 0).all()  # tile (x-1, y-1)
    assert (crop[:32, 32:, 0] == 60).all() and (crop[:32, 32:, 1] == 0).all()  # tile (x, y-1)
    assert (crop[32:, :32, 0] == 0).all() and (crop[32:, :32, 1] == 60).all()  # tile (x-1, y)
    assert (crop[32:, 32:, 0] == 60).all() and (crop[32:, 32:, 1] == 60).all()  # tile (x, y)
    # columns continue across the border: the last 32 of the western tile, then the first 32
    assert list(crop[0, :, 2]) == list(range(224, 256)) + list(range(0, 32))
