"""synthtown's nuisances of real data: the processes' statistics, the misregistration field, the off-nadir
view, another capture time, a living street, and tiny towns made with them against the clean one (what
changes, what must not, and what is recorded)."""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import mercantile
import numpy as np
import pytest

from datasets_tools.geodesy import KITTI360_FRAME
from datasets_tools.synthtown.aerial import _pixel_grid
from datasets_tools.synthtown.generate import generate
from datasets_tools.synthtown.materials import MATERIAL_ID
from datasets_tools.synthtown.mesh import MeshBuilder, Scene
from datasets_tools.synthtown.nuisances import (
    CLEAN,
    DRY,
    OFF_NADIR_STRIP_M,
    REALISM,
    MisregistrationField,
    Nuisances,
    OffNadirView,
    camera_gains,
    capture_worlds,
    gauss_markov,
    gnss_errors,
    jpeg_roundtrip,
    season_colours,
)
from datasets_tools.synthtown.presets import PRESETS
from datasets_tools.synthtown.traffic import Mover, SceneWithMovers, movers_mesh, plan_movers
from datasets_tools.synthtown.world import LANE_OFFSET, ROAD_WIDTH, SIDEWALK_WIDTH, generate_world

generate_module = importlib.import_module("datasets_tools.synthtown.generate")  # the package exports a function


def test_gauss_markov_has_its_standard_deviation_and_correlation_time():
    times = np.arange(200_000) * 0.5  # seconds
    x = gauss_markov(times, 1.5, 30.0, np.random.default_rng(0))[:, 0]
    assert abs(x.std() - 1.5) < 0.1
    lag = 60  # 30 s
    r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert abs(r - math.exp(-1)) < 0.05
    assert not gauss_markov(times[:10], 0.0, 30.0, np.random.default_rng(0)).any()


def test_gnss_errors_are_a_bias_per_drive_plus_a_slow_walk():
    times = np.arange(600) * 0.3
    assert not any(a.any() for a in gnss_errors(CLEAN, times, 0, 0))
    bias_only = Nuisances(gnss_bias_m=2.0)
    a, heading = gnss_errors(bias_only, times, 0, 0)
    b, _ = gnss_errors(bias_only, times, 0, 1)
    assert np.allclose(a, a[0]) and not np.allclose(a[0], b[0]) and not heading.any()  # constant, per drive
    drift, heading = gnss_errors(REALISM, times, 3, 0)
    again, _ = gnss_errors(REALISM, times, 3, 0)
    assert np.array_equal(drift, again)  # the seed decides
    steps = np.linalg.norm(np.diff(drift, axis=0), axis=1)
    size = np.linalg.norm(drift, axis=1).mean()
    assert 0.3 < size < 8 and steps.mean() < 0.25 * size  # metres, slowly varying: 0.3 s steps move it little
    assert 0 < np.abs(heading).max() < math.radians(5)
    gains = camera_gains(REALISM, times, 3, 0)
    assert gains.shape == (600, 3) and gains.min() > 0.4 and gains.max() < 2.5
    assert camera_gains(CLEAN, times, 3, 0) is None


def test_the_misregistration_field_is_smooth_about_its_amplitude_and_per_map_type():
    x, y = np.meshgrid(np.linspace(-400, 400, 161), np.linspace(-400, 400, 161))
    sat, road = MisregistrationField(2.0, 5, 0), MisregistrationField(2.0, 5, 1)
    dx, dy = sat(x, y)
    mag = np.hypot(dx, dy)
    assert 1.0 < math.sqrt((mag ** 2).mean()) < 2.8 and mag.max() <= 1.8 * 2.0 + 1e-9
    rx, _ = road(x, y)
    assert np.abs(dx - rx).mean() > 0.3  # satellite and road map are not displaced alike
    # smooth: 5 m apart, the field changes by little
    assert np.abs(np.diff(dx, axis=1)).max() < 0.35 and np.abs(np.diff(dy, axis=0)).max() < 0.35
    with pytest.raises(ValueError, match="misregistration_m must be a finite number >= 0"):
        Nuisances(misregistration_m=-1.0)
    with pytest.raises(ValueError, match="tile_jpeg_quality must be an integer 0-100"):
        Nuisances(tile_jpeg_quality=101)


def test_an_off_nadir_view_leans_what_stands_above_the_ground_towards_the_satellite():
    view = OffNadirView(30.0, 4)
    x = np.array([10.0, 20.0, 10.0 + OFF_NADIR_STRIP_M, -5.0])
    y = np.array([0.0, 50.0, 0.0, 0.0])
    theta, phi = view.angles(np.floor(x / OFF_NADIR_STRIP_M))
    assert np.all((theta >= math.radians(10) - 1e-12) & (theta <= math.radians(30) + 1e-12))
    assert theta[0] == theta[1] and phi[0] == phi[1]  # one strip, one view
    assert theta[0] != theta[2] and theta[0] != theta[3]  # the next strips east and west have their own
    origins, dirs = view.rays(x, y, 500.0)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    for h in (0.0, 12.0):  # where each ray is h above the ground: h tan(angle) from (x, y), towards the satellite
        t = (origins[:, 2] - h) / -dirs[:, 2]
        at = origins + t[:, None] * dirs
        expected = np.stack([x, y], 1) + h * np.tan(theta)[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
        np.testing.assert_allclose(at[:, :2], expected, atol=1e-9)
    with pytest.raises(ValueError, match="off_nadir_deg must be below 60"):
        Nuisances(off_nadir_deg=70.0)


def test_another_capture_time_changes_buildings_and_the_season_of_the_aerial_world():
    world = generate_world(PRESETS["tiny"], 0)
    assert capture_worlds(world, CLEAN, 0) == (world, world)
    n = len(world.buildings)
    aerial, drive = capture_worlds(world, Nuisances(changed_buildings=0.2), 0)
    k = round(0.2 * n)
    ids = {id(b) for b in world.buildings}
    a, d = {id(b) for b in aerial.buildings}, {id(b) for b in drive.buildings}
    assert a | d == ids and len(a & d) == n - k and len(a - d) == k // 2 and len(d - a) == k - k // 2
    assert aerial.trees is world.trees and drive.trees is world.trees  # no foliage change asked for
    assert capture_worlds(world, Nuisances(changed_buildings=0.2), 1)[0].buildings != aerial.buildings  # seeded
    leaf_off, same = capture_worlds(world, Nuisances(foliage=0.5), 0)
    assert [t.canopy_radius for t in leaf_off.trees] == pytest.approx([0.7 * t.canopy_radius for t in world.trees])
    assert same.trees is world.trees and len(leaf_off.buildings) == n
    material = np.array([MATERIAL_ID["grass"], MATERIAL_ID["roof"], MATERIAL_ID["canopy"]])
    colour = np.array([[0.3, 0.47, 0.2], [0.5, 0.5, 0.5], [0.2, 0.4, 0.1]])
    out = season_colours(colour, material, [MATERIAL_ID["grass"], MATERIAL_ID["canopy"]], 1.0)
    assert np.array_equal(out[1], colour[1]) and np.allclose(out[0], 0.4 * colour[0] + 0.6 * np.array(DRY))
    with pytest.raises(ValueError, match="changed_buildings and foliage must lie in"):
        Nuisances(foliage=1.5)


def _tile_shift(clean: Path, other: Path) -> tuple[float, float]:
    """(dx, dy) pixels by which ``other``'s tile content is moved against ``clean``'s (phase correlation)."""
    a = cv2.cvtColor(cv2.imread(str(clean)), cv2.COLOR_BGR2GRAY).astype(np.float32)
    b = cv2.cvtColor(cv2.imread(str(other)), cv2.COLOR_BGR2GRAY).astype(np.float32)
    (sx, sy), _ = cv2.phaseCorrelate(a, b)
    return sx, sy


# every nuisance of --realism but those that change what the drives' sensors see (changed buildings, traffic)
AERIAL_AND_SENSORS = replace(REALISM, changed_buildings=0.0, cars_per_km=0.0, people_per_km=0.0)


@pytest.fixture(scope="module")
def realism_tiny(synthtown_tiny_config, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("realism") / "tiny"
    generate(out, replace(synthtown_tiny_config, nuisances=AERIAL_AND_SENSORS), progress=False, workers=2)
    return out


def test_a_realism_town_changes_what_each_nuisance_touches_and_nothing_else(synthtown_tiny, realism_tiny,
                                                                          synthtown_tiny_config):
    clean_params = json.loads((synthtown_tiny / "synthtown.json").read_text())["params"]
    params = json.loads((realism_tiny / "synthtown.json").read_text())["params"]
    assert "nuisances" not in clean_params  # a clean town keeps the parameters towns had before
    assert params["nuisances"] == AERIAL_AND_SENSORS.active() and params["nuisances"]["tile_jpeg_quality"] == 80
    # the pyramid reaches as far as the GNSS positions may (4 sd), so every frame's tile exists
    margin = AERIAL_AND_SENSORS.position_margin_m()
    assert margin == pytest.approx(4 * math.hypot(1.0, 1.5))
    clean_bounds = json.loads((synthtown_tiny / "synthtown.json").read_text())["tiles"]["bounds_lonlat"]
    bounds = json.loads((realism_tiny / "synthtown.json").read_text())["tiles"]["bounds_lonlat"]
    south_m = (clean_bounds[1] - bounds[1]) * 111_320.0
    assert south_m == pytest.approx(margin, rel=0.02)  # the pyramid's area reaches that much farther
    seq = "synthtown_drive_0000_sync"
    # the LiDAR scans and the true poses are untouched
    for rel in (f"data_3d_raw/{seq}/velodyne_points/data/0000000003.bin", f"data_poses/{seq}/poses.txt"):
        assert (synthtown_tiny / rel).read_bytes() == (realism_tiny / rel).read_bytes(), rel
    # the OXTS positions and headings carry a slowly varying error of a few metres
    oxts = sorted((realism_tiny / f"data_poses/{seq}/oxts/data").glob("*.txt"))
    err = []
    for path in oxts:
        a = [float(v) for v in path.read_text().split()]
        b = [float(v) for v in (synthtown_tiny / f"data_poses/{seq}/oxts/data" / path.name).read_text().split()]
        dn = math.radians(a[0] - b[0]) * 6378137.0
        de = math.radians(a[1] - b[1]) * 6378137.0 * math.cos(math.radians(b[0]))
        err.append((de, dn, a[5] - b[5]))
    err = np.array(err)
    assert 0.2 < np.linalg.norm(err[:, :2], axis=1).mean() < 8 and np.abs(err[:, 2]).max() > 0
    size = np.linalg.norm(err[:, :2], axis=1).mean()
    assert np.linalg.norm(np.diff(err[:, :2], axis=0), axis=1).mean() < 0.5 * size  # slowly varying
    # the camera's exposure and white balance drift: same scene, other gains
    img = f"data_2d_raw/{seq}/image_00/data_rect/0000000003.png"
    a = cv2.imread(str(synthtown_tiny / img)).astype(np.float64)
    b = cv2.imread(str(realism_tiny / img)).astype(np.float64)
    assert not np.array_equal(a, b)
    ratio = b[a > 40].mean() / a[a > 40].mean()
    assert 0.5 < ratio < 2.0
    # the road map is displaced by its field: a deepest-zoom tile moved by the field at its centre
    summary = json.loads((synthtown_tiny / "synthtown.json").read_text())
    zmax = max(summary["tiles"]["zooms"])
    tiles = sorted((synthtown_tiny / f"tiles/roadmap/{zmax}").rglob("*.png"))

    def structure(path: Path) -> float:  # edges across both axes: a tile whose shift both axes can show
        g = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY).astype(np.float32)
        return min(float(np.abs(np.diff(g, axis=0)).sum()), float(np.abs(np.diff(g, axis=1)).sum()))

    centre = summary["world_frame"]["town_centre_xy"]
    field = MisregistrationField(REALISM.misregistration_m, synthtown_tiny_config.seed, 1)  # roadmap: style 1
    errors = []
    for tile_path in sorted(tiles, key=structure)[-3:]:
        sx, sy = _tile_shift(tile_path, realism_tiny / tile_path.relative_to(synthtown_tiny))
        tile = mercantile.Tile(int(tile_path.parent.name), int(tile_path.stem), zmax)
        x, y = _pixel_grid(tile, KITTI360_FRAME, centre)  # the pixel centres in the town's frame, as rendered
        metres_per_px = float(x[1] - x[0])
        fx, fy = (float(v) for v in field(np.array((x[127] + x[128]) / 2), np.array((y[127] + y[128]) / 2)))
        assert math.hypot(fx, fy) > 0.5  # a shift the check can see
        errors.append(math.hypot(sx * metres_per_px - fx, -sy * metres_per_px - fy))  # image rows run south
    assert float(np.median(errors)) < 0.3, errors


def test_satellite_tiles_go_through_jpeg_and_road_maps_stay_lossless(monkeypatch, tmp_path):
    """A tile task with a JPEG quality writes the satellite render as JPEG gives it back, the road map as
    rendered; the off-nadir view goes to the satellite renderer only."""
    rgb = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    calls = {}
    monkeypatch.setattr(generate_module, "_scene", lambda key: None)
    monkeypatch.setattr(generate_module, "render_satellite", lambda *a, **k: calls.setdefault("satellite", a) and rgb)
    monkeypatch.setattr(generate_module, "render_roadmap", lambda *a, **k: calls.setdefault("roadmap", a) and rgb)
    tile = mercantile.Tile(1000, 1000, 20)
    view = OffNadirView(30.0, 0)
    for style in ("satellite", "roadmap"):
        task = generate_module._TileTask(style, tmp_path / style, (tile,), None, KITTI360_FRAME, (0.0, 0.0), 0,
                                         None, 80, view if style == "satellite" else None)
        task()
        written = cv2.imread(str(tmp_path / style / "20/1000/1000.png"))
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        expected = jpeg_roundtrip(bgr, 80) if style == "satellite" else bgr
        assert np.array_equal(written, expected), style
        assert style == "roadmap" or not np.array_equal(written, bgr)
    assert calls["satellite"][-1] is view and view not in calls["roadmap"]  # the road map stays planimetric


# ----------------------------------------------------------------------------------- a living street
def test_a_mover_follows_its_path_at_its_speed_and_comes_back():
    path = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0]])
    m = Mover(path, 10.0, 5.0, (4.3, 1.8, 1.5), (0.5, 0.5, 0.5), True)
    assert m.pose(0.0) == pytest.approx((10.0, 0.0, 0.0))
    x, y, yaw = m.pose(20.0)  # 110 m along: 10 m up the second leg
    assert (x, y) == pytest.approx((100.0, 10.0)) and yaw == pytest.approx(math.pi / 2)
    assert m.pose(30.0)[:2] == pytest.approx((10.0, 0.0))  # 160 m: the path is 150 m, back to 10 m along


def test_movers_keep_to_lanes_and_sidewalks_and_leave_the_vehicle_room():
    world = generate_world(PRESETS["tiny"], 0)
    km = sum(e.length for e in world.edges if len(e.points) >= 2 and e.length > 1.0) / 1000
    movers = plan_movers(world, 20.0, 30.0, 0, 1)
    cars = [m for m in movers if m.car]
    assert len(cars) == round(20 * km) and len(movers) - len(cars) == round(30 * km)
    assert plan_movers(world, 0.0, 0.0, 0, 1) == []
    assert [m.start_m for m in plan_movers(world, 20.0, 30.0, 0, 1)] == [m.start_m for m in movers]  # seeded
    assert [m.start_m for m in plan_movers(world, 20.0, 30.0, 0, 2)] != [m.start_m for m in movers]  # per drive
    for m in movers[:: max(1, len(movers) // 12)]:  # each path point at its offset from its road's centreline
        dists = [np.linalg.norm(m.path - pts, axis=1) for e in world.edges if len(e.points) == len(m.path)
                 for pts in (np.asarray(e.points), np.asarray(e.points)[::-1])]
        best = min(dists, key=lambda d: d.max())
        expected = LANE_OFFSET if m.car else ROAD_WIDTH / 2 + SIDEWALK_WIDTH / 2
        assert best == pytest.approx(np.full(len(best), expected), abs=1e-6)
    x, y, _ = movers[0].pose(3.0)
    near = movers_mesh(movers[:1], 3.0, np.array([x + 1.0, y]))
    far = movers_mesh(movers[:1], 3.0, np.array([x + 200.0, y]))
    assert near is None and far is None  # too near the vehicle, beyond what it sees
    seen = movers_mesh(movers[:1], 3.0, np.array([x + 20.0, y]))
    assert seen is not None and len(seen.triangles) == 24  # a car: body and cabin, 12 triangles each


def test_a_scene_with_movers_returns_the_nearer_hit_and_their_attributes():
    mb = MeshBuilder()
    mb.add_box(0.0, 0.0, 0.0, 40.0, 40.0, -1.0, 0.0, "asphalt")  # the town: a slab, its top at z = 0
    town = Scene(mb.build())
    person = MeshBuilder()
    person.add_box(5.0, 0.0, 0.0, 0.5, 0.5, 0.0, 1.75, "car_body", (0.9, 0.1, 0.1))
    scene = SceneWithMovers(town, person.build())
    origins = np.array([[5.0, 0.0, 10.0], [-5.0, 0.0, 10.0]])
    dirs = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    hit = scene.cast(origins, dirs)
    assert hit["t"] == pytest.approx([10.0 - 1.75, 10.0], abs=1e-4)
    n = len(town.mesh.triangles)
    assert hit["prim"][0] >= n and 0 <= hit["prim"][1] < n
    assert list(scene.mesh.material[hit["prim"]]) == [MATERIAL_ID["car_body"], MATERIAL_ID["asphalt"]]
    assert scene.mesh.colour[hit["prim"][:1]][0] == pytest.approx((0.9, 0.1, 0.1))
    sun = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    assert list(scene.occluded(np.array([[5.0, 0.0, 0.5], [-5.0, 0.0, 0.5]]), sun)) == [True, False]


def test_a_street_with_traffic_changes_the_drives_and_never_the_tiles(synthtown_tiny, synthtown_tiny_config,
                                                                   tmp_path):
    out = tmp_path / "traffic"
    generate(out, replace(synthtown_tiny_config, nuisances=Nuisances(cars_per_km=30.0, people_per_km=60.0)),
             progress=False, workers=2)
    for style in ("satellite", "roadmap"):  # the movers are never in the capture
        for tile in sorted((synthtown_tiny / "tiles" / style).rglob("*.png"))[::7]:
            assert tile.read_bytes() == (out / tile.relative_to(synthtown_tiny)).read_bytes()
    seq = "synthtown_drive_0000_sync"
    scans = sorted((synthtown_tiny / f"data_3d_raw/{seq}/velodyne_points/data").glob("*.bin"))
    changed = [p.name for p in scans
               if p.read_bytes() != (out / p.relative_to(synthtown_tiny)).read_bytes()]
    assert len(changed) > len(scans) // 2  # at this density most frames see a mover
    img = f"data_2d_raw/{seq}/image_00/data_rect"
    assert any((synthtown_tiny / img / n).read_bytes() != (out / img / n).read_bytes()
               for n in (p.stem + ".png" for p in scans))
