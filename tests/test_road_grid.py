"""The grid database on the road network (agplace.data.road_grid): the road colour found on the road map,
the centreline as the ridge of the distance to the road's edge, entries moved onto it with the crop's
shift, one per cell or along the centreline at a spacing, and the shifted entries read by the tile loader
and by the geometric check where their crop is centred."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from agplace.baselines.geometric import GeometricParams, edge_image, edge_map, grid_for
from agplace.data import GridTile, TileDataset, TileTransform
from agplace.data.road_grid import (
    RoadStyle,
    centreline,
    centreline_shifts,
    lane_lines,
    road_grid,
    road_mask,
    thin,
)
from agplace.evaluation.request import EvalError, EvalRequest

SIZE, CROP, MPP = 512, 256, 0.1  # 51.2 m tiles; a 12.5 m cell is 125 px, within the 128 px a crop may move
GROUND, BUILDING = (236, 233, 226), (214, 204, 194)


def _tile(roads: list[tuple[int, int, int, int]]) -> np.ndarray:
    """A road-map-like tile: ground, one building, white road rectangles (x0, y0, x1, y1 pixels, inclusive)."""
    img = np.full((SIZE, SIZE, 3), GROUND, np.uint8)
    cv2.rectangle(img, (20, 20), (90, 70), BUILDING, -1)
    for x0, y0, x1, y1 in roads:
        img[y0:y1 + 1, x0:x1 + 1] = 255
    return img


def _write(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path


def test_road_mask_takes_the_style_colour_within_its_tolerance():
    img = _tile([(0, 300, 511, 339)])
    img[310, 10] = (250, 247, 244)  # JPEG-like noise on the road stays road
    mask = road_mask(img, RoadStyle())
    assert mask[300:340].all() and not mask[:300].any() and not mask[340:].any()
    assert not road_mask(img, RoadStyle(tolerance=4))[310, 10]
    yellow = RoadStyle(colour=(252, 214, 164))
    assert not road_mask(img, yellow).any()
    with pytest.raises(ValueError, match="three values"):
        RoadStyle(colour=(255, 255))
    with pytest.raises(ValueError, match="0-255"):
        RoadStyle(colour=(0, 0, 300))


def test_centreline_is_the_middle_of_each_road():
    mask = road_mask(_tile([(0, 300, 511, 339), (200, 0, 239, 511)]), RoadStyle())
    line = centreline(mask, 5.0)
    rows = np.nonzero(line[:, 100])[0]  # the east-west road, away from the junction: rows 300-339
    cols = np.nonzero(line[100, :])[0]  # the north-south road: columns 200-239
    assert set(rows) <= {319, 320} and len(rows) >= 1
    assert set(cols) <= {219, 220} and len(cols) >= 1
    assert not line[~mask].any()
    # a road narrower than the narrowest that counts has no centreline
    assert not centreline(road_mask(_tile([(0, 300, 511, 303)]), RoadStyle()), 5.0).any()


def test_lane_lines_are_a_quarter_of_the_width_off_the_centreline():
    mask = road_mask(_tile([(0, 300, 511, 339)]), RoadStyle())  # 40 px wide: lanes 10 px either side of 319.5
    lanes = lane_lines(mask, 5.0, 100.0)
    rows = set(np.nonzero(lanes[:, 100])[0])
    assert rows and rows <= {308, 309, 310, 311, 328, 329, 330, 331}
    assert rows & {308, 309, 310, 311} and rows & {328, 329, 330, 331}  # both directions
    assert not lanes[~mask].any()
    d = centreline_shifts(_tile([(0, 300, 511, 339)]), 250, RoadStyle(), MPP, lanes=True)
    assert set(np.abs(d[:, 1] + 256 - 319.5)) <= {8.5, 9.5, 10.5, 11.5}
    with pytest.raises(ValueError, match="narrowest < widest"):
        RoadStyle(min_width_m=5.0, max_width_m=4.0)


def test_centreline_shifts_nearest_first_within_the_window():
    img = _tile([(300, 0, 339, 511)])  # a north-south road 44-83 px east of the centre
    d = centreline_shifts(img, 250, RoadStyle(), MPP)
    assert len(d) > 100 and set(d[:, 0]) <= {63, 64}
    assert tuple(d[0]) in {(63, 0), (64, 0)}  # the nearest: level with the centre
    assert (np.hypot(d[:, 0], d[:, 1])[1:] >= np.hypot(d[:, 0], d[:, 1])[:-1]).all()
    assert np.abs(d).max() <= 125
    assert len(centreline_shifts(img, 100, RoadStyle(), MPP)) == 0  # the road lies outside a 10 m window


def _grid(tmp: Path) -> list[GridTile]:
    """Three 12.5 m lattice points along a row: a road through the first cell east of its point, none in the
    second, an east-west road through the third's cell north of its point."""
    specs = [
        ("a", (1000.0, 2000.0), [(280, 0, 319, 511)]),   # centreline 44 px = 4.4 m east, the road north-south
        ("b", (1012.5, 2000.0), []),
        ("c", (1025.0, 2000.0), [(0, 180, 511, 219)]),   # an east-west road 56 px = 5.6 m north of the point
    ]
    out = []
    for name, xy, roads in specs:
        img = _tile(roads)
        out.append(GridTile(name, xy, {"roadmap": _write(tmp / f"roadmap/{name}.png", img),
                                       "satellite": _write(tmp / f"satellite/{name}.png", img[:, :, ::-1].copy())}))
    return out


def test_road_grid_one_entry_per_road_cell_moved_onto_the_centreline(tmp_path):
    grid = _grid(tmp_path)
    roads = road_grid(grid, 12.5, MPP, SIZE, CROP)
    assert [r.id for r in roads] == ["a", "c"]
    a, c = roads
    assert a.shift[0] in (43, 44) and a.shift[1] == 0
    assert a.xy == pytest.approx((1000.0 + a.shift[0] * MPP, 2000.0))  # right is east
    assert c.shift[0] == 0 and c.shift[1] in (-56, -57)
    assert c.xy == pytest.approx((1025.0, 2000.0 - c.shift[1] * MPP))  # up is north
    assert c.xy[1] > 2005.0


def test_road_grid_spacing_follows_the_centreline(tmp_path):
    roads = road_grid(_grid(tmp_path), 12.5, MPP, SIZE, CROP, spacing_m=2.5)
    xy = np.array([r.xy for r in roads])
    assert {r.id for r in roads} == {"a", "c"}
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 1e9
    assert gaps.min() >= 2.5 - 1e-9
    on_a = xy[[r.id == "a" for r in roads]]
    # along the north-south road: one entry every 2.5-5 m over the 12.5 m cell, all 4.3-4.4 m east
    assert 3 <= len(on_a) <= 6 and np.ptp(on_a[:, 1]) >= 7.5
    assert np.allclose(on_a[:, 0], 1004.35, atol=0.06)
    with pytest.raises(ValueError, match="spacing"):
        road_grid(_grid(tmp_path), 12.5, MPP, SIZE, CROP, spacing_m=20.0)


def test_road_grid_refuses_a_cell_the_crop_cannot_reach_and_a_point_without_a_road_map(tmp_path):
    grid = _grid(tmp_path)
    with pytest.raises(ValueError, match="build tiles of at least 556 px"):
        road_grid(grid, 30.0, MPP, SIZE, CROP)
    bare = [GridTile("x", (0.0, 0.0), {"satellite": grid[0].tiles["satellite"]}, line=7)]
    with pytest.raises(ValueError, match="grid point x \\(line 7\\): no roadmap tile"):
        road_grid(bare, 12.5, MPP, SIZE, CROP)


def test_thin_keeps_the_first_of_each_close_group():
    xy = np.array([(0, 0), (1, 0), (3, 0), (3.5, 0), (10, 0)], np.float64)
    assert thin(xy, 2.0) == [0, 2, 4]
    assert thin(xy[:1], 2.0) == [0] and thin(xy[:0], 2.0) == []


def test_shifted_entries_load_and_match_where_their_crop_is_centred(tmp_path):
    grid = road_grid(_grid(tmp_path), 12.5, MPP, SIZE, CROP)
    tf = TileTransform(CROP, 64)
    ds = TileDataset(grid, ["roadmap"], tf)
    for i, entry in enumerate(grid):
        img = cv2.cvtColor(cv2.imread(str(entry.tiles["roadmap"])), cv2.COLOR_BGR2RGB)
        assert torch.equal(ds.tiles(i)["roadmap"], tf(img, entry.shift))
        assert not torch.equal(ds.tiles(i)["roadmap"], tf(img))
    # the geometric check's edge image of a shifted entry is that of the tile moved under it
    params = GeometricParams()
    g = grid_for({"metres_per_pixel": MPP, "size_px": SIZE}, CROP, params)
    img = _tile([(300, 0, 339, 511), (0, 180, 511, 219)])
    dx, dy = 40, -24
    moved = np.roll(img, (-dy, -dx), axis=(0, 1))
    side = g.m * g.downsample
    assert side + 2 * 40 <= SIZE  # the window stays inside both tiles: no wrapped pixels reach it
    assert np.allclose(edge_image(img, g, params, (dx, dy)), edge_image(moved, g, params), atol=1e-5)
    assert edge_map(img, params).shape == (SIZE, SIZE)


def test_request_refuses_road_options_without_a_grid():
    with pytest.raises(EvalError, match="needs --database grid"):
        EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), grid_roads=True)
    with pytest.raises(EvalError, match="needs --grid-on-roads"):
        EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), database="grid", road_spacing=2.5)
    with pytest.raises(EvalError, match="needs --grid-on-roads"):
        EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), database="grid", road_lanes=True)
    with pytest.raises(EvalError, match="positive"):
        EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), database="grid", grid_roads=True, road_spacing=0.0)
    req = EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), database="grid", grid_roads=True)
    assert req.database_label == "grid on roads"
