"""synthtown: the raw KITTI-360 layout parses back, sensors agree with the ground truth, determinism."""

from __future__ import annotations

import hashlib
import importlib
import itertools
import json
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import mercantile
import numpy as np
import pytest
import shapely
from shapely.geometry import Point, shape
from shapely.strtree import STRtree

from datasets_tools.geodesy import KITTI360_FRAME
from datasets_tools.kitti360_format import (
    parse_timestamp,
    read_calib_file,
    read_cam_to_pose,
    read_cam_to_velo,
    read_oxts,
    read_poses,
    read_velodyne,
)
from datasets_tools.synthtown import PRESETS, SynthtownConfig, SynthtownError, generate
from datasets_tools.synthtown.aerial import build_parent_tile
from datasets_tools.synthtown.geojson import world_geojson
from datasets_tools.synthtown.materials import ROADMAP_COLOURS
from datasets_tools.synthtown.world import generate_world
from datasets_tools.tiles import TILE_SIZE, tile_pixel_centres


def _sequences(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "data_poses").iterdir())


def _summary(root: Path) -> dict:
    return json.loads((root / "synthtown.json").read_text())


def test_raw_layout_parses_back(synthtown_tiny: Path):
    root = synthtown_tiny
    seqs = _sequences(root)
    assert len(seqs) == PRESETS["tiny"].n_sequences
    w, h = PRESETS["tiny"].image_size
    calib = read_calib_file(root / "calibration/perspective.txt")
    assert calib["P_rect_00"].size == 12 and tuple(calib["S_rect_00"]) == (w, h)
    cam_to_pose = read_cam_to_pose(root / "calibration/calib_cam_to_pose.txt")
    cam_to_velo = read_cam_to_velo(root / "calibration/calib_cam_to_velo.txt")
    for m in (cam_to_pose, cam_to_velo):
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-9)
    for seq in seqs:
        frames, _poses = read_poses(root / f"data_poses/{seq}/poses.txt")
        assert (np.loadtxt(root / f"data_poses/{seq}/poses.txt", ndmin=2).shape[1]) == 13
        images = sorted((root / f"data_2d_raw/{seq}/image_00/data_rect").glob("*.png"))
        scans = sorted((root / f"data_3d_raw/{seq}/velodyne_points/data").glob("*.bin"))
        oxts = sorted((root / f"data_poses/{seq}/oxts/data").glob("*.txt"))
        assert len(images) == len(scans) == len(oxts) == len(frames) > 20
        assert [p.stem for p in images] == [f"{f:010d}" for f in frames]
        for name in ("image_00", "velodyne_points"):
            folder = "data_2d_raw" if name == "image_00" else "data_3d_raw"
            stamps = (root / f"{folder}/{seq}/{name}/timestamps.txt").read_text().splitlines()
            times = [parse_timestamp(s) for s in stamps]
            assert len(times) == len(frames) and all(a < b for a, b in itertools.pairwise(times))
        for k in (0, len(frames) // 2, len(frames) - 1):
            img = cv2.imread(str(images[k]), cv2.IMREAD_UNCHANGED)
            assert img is not None and img.shape == (h, w, 3) and img.dtype == np.uint8
            raw = np.fromfile(scans[k], dtype=np.float32)
            assert raw.size % 4 == 0
            pts = read_velodyne(scans[k])
            assert pts.shape[1] == 4 and len(pts) > 2000 and np.isfinite(pts).all()
            assert (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all()
            assert read_oxts(oxts[k]).shape == (30,)


def test_oxts_agree_with_poses(synthtown_tiny: Path):
    """Without GNSS noise, lat/lon/yaw of the OXTS packets give back poses.txt (KITTI-360 convention)."""
    for seq in _sequences(synthtown_tiny):
        frames, poses = read_poses(synthtown_tiny / f"data_poses/{seq}/poses.txt")
        for f, pose in zip(frames, poses):
            o = read_oxts(synthtown_tiny / f"data_poses/{seq}/oxts/data/{f:010d}.txt")
            x, y = KITTI360_FRAME.to_xy(o[0], o[1])
            assert abs(x - pose[0, 3]) < 1e-4 and abs(y - pose[1, 3]) < 1e-4 and abs(o[2] - pose[2, 3]) < 1e-6
            assert abs(np.arctan2(pose[1, 0], pose[0, 0]) - o[5]) < 1e-6


def _ground_truth(root: Path):
    feats = json.loads((root / "world.geojson").read_text())["features"]
    s = _summary(root)
    cx, cy = s["world_frame"]["town_centre_xy"]

    def to_local(geom):
        def f(lonlat: np.ndarray) -> np.ndarray:
            x, y = KITTI360_FRAME.to_xy(lonlat[:, 1], lonlat[:, 0])
            return np.stack([x - cx, y - cy], 1)

        return shapely.transform(geom, f)

    buildings = [to_local(shape(f["geometry"])) for f in feats if f["properties"]["kind"] == "building"]
    trees = [(to_local(shape(f["geometry"])), f["properties"]) for f in feats if f["properties"]["kind"] == "tree"]
    roads = [to_local(shape(f["geometry"])) for f in feats if f["properties"]["kind"] == "road"]
    return buildings, trees, roads, (cx, cy), s["world_frame"]["road_altitude_m"]


def test_lidar_above_2m_hits_buildings_or_trees(synthtown_tiny: Path):
    """LiDAR points >2 m above the road, moved to the world with calibration and poses, lie inside a
    building footprint or a tree canopy of world.geojson."""
    root = synthtown_tiny
    buildings, trees, _, (cx, cy), road_alt = _ground_truth(root)
    solids = [b.buffer(0.15) for b in buildings] + [p.buffer(t["canopy_radius"] + 0.15) for p, t in trees]
    tree_index = STRtree(solids)
    velo_to_pose = read_cam_to_pose(root / "calibration/calib_cam_to_pose.txt") @ np.linalg.inv(
        read_cam_to_velo(root / "calibration/calib_cam_to_velo.txt"))
    n_high = 0
    for seq in _sequences(root):
        frames, poses = read_poses(root / f"data_poses/{seq}/poses.txt")
        for k in range(0, len(frames), 10):
            pts = read_velodyne(root / f"data_3d_raw/{seq}/velodyne_points/data/{frames[k]:010d}.bin")
            m = poses[k] @ velo_to_pose
            xyz = pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
            high = xyz[xyz[:, 2] - road_alt > 2.0]
            n_high += len(high)
            inside = np.zeros(len(high), bool)
            hits = tree_index.query([Point(x - cx, y - cy) for x, y in high[:, :2]], predicate="intersects")
            inside[np.unique(hits[0])] = True
            assert inside.all(), f"{seq} frame {k}: {int((~inside).sum())} high points outside every solid"
    assert n_high > 5000  # the check is not vacuous


def _pixels_in(tiles_root: Path, polys, zoom: int, shrink: float, centre):
    """Colours [N, 3] of the zoom-level tile pixels whose centres lie inside ``polys`` shrunk by ``shrink``."""
    cx, cy = centre
    out = []
    for poly in polys:
        inner = poly.buffer(-shrink)
        if inner.is_empty:
            continue
        minx, miny, maxx, maxy = inner.bounds
        lat0, lon0 = KITTI360_FRAME.to_latlon(minx + cx, miny + cy)
        lat1, lon1 = KITTI360_FRAME.to_latlon(maxx + cx, maxy + cy)
        for t in mercantile.tiles(float(lon0), float(lat0), float(lon1), float(lat1), zooms=[zoom]):
            img = cv2.cvtColor(cv2.imread(str(tiles_root / f"{t.z}/{t.x}/{t.y}.png")), cv2.COLOR_BGR2RGB)
            wx, wy = tile_pixel_centres(t)
            x, _ = KITTI360_FRAME.from_web_mercator(wx, 0 * wx)
            _, y = KITTI360_FRAME.from_web_mercator(0 * wy, wy)
            xx, yy = np.meshgrid(x - cx, y - cy)
            mask = shapely.contains_xy(inner, xx, yy)
            out.append(img[mask])
    return np.concatenate(out) if out else np.zeros((0, 3), np.uint8)


def test_tiles_under_footprints_are_not_road(synthtown_tiny: Path):
    root = synthtown_tiny
    buildings, _, roads, centre, _ = _ground_truth(root)
    zoom = max(_summary(root)["tiles"]["zooms"])
    road_strips = [r.buffer(1.0) for r in roads]
    # road map: every pixel well inside a footprint has the building fill; the road centre is road
    rm_build = _pixels_in(root / "tiles/roadmap", buildings, zoom, 0.6, centre)
    rm_road = _pixels_in(root / "tiles/roadmap", road_strips, zoom, 0.0, centre)
    assert len(rm_build) > 1000 and len(rm_road) > 1000
    assert (rm_build == ROADMAP_COLOURS["roof"]).all(axis=1).all()
    assert (rm_road == ROADMAP_COLOURS["asphalt"]).all(axis=1).mean() > 0.9
    # satellite: roofs are far from the asphalt colour seen along the road centres
    sat_build = _pixels_in(root / "tiles/satellite", buildings, zoom, 0.6, centre).astype(float)
    sat_road = _pixels_in(root / "tiles/satellite", road_strips, zoom, 0.0, centre).astype(float)
    asphalt = np.median(sat_road, axis=0)
    road_like = np.linalg.norm(sat_build - asphalt, axis=1) < 25.0
    assert road_like.mean() < 0.02, f"{road_like.mean():.3f} of roof pixels look like asphalt {asphalt}"
    assert (np.linalg.norm(sat_road - asphalt, axis=1) < 25.0).mean() > 0.5


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _break(town: Path) -> None:
    """No completion mark, a frame's image and another's scan gone, tiles of both pyramids and levels gone."""
    (town / "synthtown.json").unlink()
    seq = _sequences(town)[0]
    for rel in (f"data_2d_raw/{seq}/image_00/data_rect/0000000003.png",
                f"data_3d_raw/{seq}/velodyne_points/data/0000000004.bin"):
        (town / rel).unlink()
    column = next((town / "tiles/satellite/20").iterdir())  # one x of zoom 20, its z19 parents kept
    shutil.rmtree(column)
    shutil.rmtree(town / "tiles/roadmap/19")  # every road-map parent, its children kept
    other = sorted((town / "tiles/satellite/20").iterdir())[-1]  # another x, and its parents' column:
    shutil.rmtree(other)  # those parents are built from two children rendered again and two read back
    shutil.rmtree(town / f"tiles/satellite/19/{int(other.name) // 2}")


def test_resuming_a_broken_town_restores_its_bytes(synthtown_tiny: Path, synthtown_tiny_config, tmp_path: Path):
    """A copy of the session's town (rendered by two processes), broken, is completed by one process to the
    very same files."""
    ref = _digest(synthtown_tiny)
    again = tmp_path / "again"
    shutil.copytree(synthtown_tiny, again)
    _break(again)
    assert _digest(again) != ref
    generate(again, synthtown_tiny_config, progress=False, workers=1)
    assert _digest(again) == ref and len(ref) > 500


@pytest.mark.slow  # renders the whole tiny town again (10 s): `make test-all` runs it
def test_same_seed_same_bytes_and_resume(synthtown_tiny: Path, synthtown_tiny_config, tmp_path: Path):
    """A second run (one process instead of two) gives identical files; so does resuming a broken run."""
    again = tmp_path / "again"
    generate(again, synthtown_tiny_config, progress=False, workers=1)
    ref = _digest(synthtown_tiny)
    assert _digest(again) == ref and len(ref) > 500
    _break(again)
    generate(again, synthtown_tiny_config, progress=False, workers=1)
    assert _digest(again) == ref


def test_rerun_reuses_and_refuses_other_parameters(synthtown_tiny: Path, synthtown_tiny_config):
    assert generate(synthtown_tiny, synthtown_tiny_config, progress=False)["reused"] is True
    with pytest.raises(SynthtownError, match="other parameters"):
        generate(synthtown_tiny, SynthtownConfig(preset="tiny", seed=5), progress=False)


def test_refuses_a_town_of_an_older_schema(synthtown_tiny: Path, synthtown_tiny_config, tmp_path: Path):
    """A town written before the pose frame became KITTI-360's (schema 1) is refused, saying why, not reused."""
    old = tmp_path / "old"
    old.mkdir()
    mark = json.loads((synthtown_tiny / "synthtown.json").read_text())
    mark["params"]["schema_version"] = 1
    (old / "synthtown.json").write_text(json.dumps(mark))
    with pytest.raises(SynthtownError, match=r"synthtown of schema 1, this tool writes schema 2: KITTI-360's pose frame"):
        generate(old, synthtown_tiny_config, progress=False)


def test_refuses_a_town_whose_preset_changed_under_its_name(synthtown_tiny: Path, synthtown_tiny_config,
                                                            tmp_path: Path):
    """A preset's sensors can change under its name (the demo preset's did): a finished town, or an
    interrupted one, made with the old parameters is refused, naming what differs, not reused."""
    done = tmp_path / "done"
    done.mkdir()
    summary = _summary(synthtown_tiny)
    summary["preset"]["image_size"] = [704, 188]
    (done / "synthtown.json").write_text(json.dumps(summary))
    with pytest.raises(SynthtownError, match=r"image_size \[704, 188\] there, \[352, 96\] here"):
        generate(done, synthtown_tiny_config, progress=False)
    partial = tmp_path / "partial"
    partial.mkdir()
    preset = dict(summary["preset"], image_size=[352, 96], lidar_columns=1440)
    (partial / ".synthtown-params.json").write_text(json.dumps({"params": summary["params"], "preset": preset}))
    with pytest.raises(SynthtownError, match="lidar_columns 1440 there, 720 here"):
        generate(partial, synthtown_tiny_config, progress=False)


def test_demo_and_demo_full_differ_only_in_sensor_resolution():
    """The paper tables were run on demo-full's town: the same world, drives and tiles as demo's."""
    demo, full = PRESETS["demo"].to_dict(), PRESETS["demo-full"].to_dict()
    sensors = {"name", "image_size", "lidar_columns"}
    assert {k for k in demo if demo[k] != full[k]} == sensors
    assert full["image_size"] == (704, 188) and full["lidar_columns"] == 1440
    # the demo's camera stays above the 64 px its perspective consumers resize to
    assert min(demo["image_size"]) >= 64 and demo["lidar_beams"] == full["lidar_beams"] == 64


def test_other_seed_other_town():
    frame_ll = lambda x, y: (x, y)  # noqa: E731  (plain local coordinates suffice to compare)
    a = world_geojson(generate_world(PRESETS["tiny"], 0), frame_ll)
    b = world_geojson(generate_world(PRESETS["tiny"], 1), frame_ll)
    assert a == world_geojson(generate_world(PRESETS["tiny"], 0), frame_ll)
    assert a != b


def test_pyramid_matches_mercantile(synthtown_tiny: Path):
    """The pyramid holds exactly the children of the zoom-19 tiles covering the town plus its margin."""
    s = _summary(synthtown_tiny)
    w, south, e, n = s["tiles"]["bounds_lonlat"]
    z19 = set(mercantile.tiles(w, south, e, n, zooms=[19]))
    z20 = {c for t in z19 for c in mercantile.children(t)}
    for style in ("satellite", "roadmap"):
        for z, expected in ((19, z19), (20, z20)):
            on_disk = {mercantile.Tile(int(p.parent.name), int(p.stem), z)
                       for p in (synthtown_tiny / f"tiles/{style}/{z}").glob("*/*.png")}
            assert on_disk == expected
    t = next(iter(z20))
    img = cv2.imread(str(synthtown_tiny / f"tiles/satellite/20/{t.x}/{t.y}.png"))
    assert img.shape == (TILE_SIZE, TILE_SIZE, 3)


def test_parent_tile_from_children_in_memory_or_on_disk(synthtown_tiny: Path, tmp_path: Path):
    """A parent built from its children handed over as arrays (as the renderer has them) has the bytes of
    one built from the files, and of the one in the pyramid."""
    root = synthtown_tiny / "tiles/satellite"
    parent = next(mercantile.Tile(int(p.parent.name), int(p.stem), 19) for p in (root / "19").glob("*/*.png"))
    children = {c: cv2.imread(str(root / f"20/{c.x}/{c.y}.png")) for c in mercantile.children(parent)}
    for handed in (children, dict(list(children.items())[:2]), {}):
        out = tmp_path / f"from-{len(handed)}"
        for c in mercantile.children(parent):  # the children not handed over are read from out
            if c not in handed:
                (out / f"20/{c.x}").mkdir(parents=True, exist_ok=True)
                shutil.copy(root / f"20/{c.x}/{c.y}.png", out / f"20/{c.x}/{c.y}.png")
        build_parent_tile(out, parent, handed)
        rel = f"19/{parent.x}/{parent.y}.png"
        assert (out / rel).read_bytes() == (root / rel).read_bytes()
    with pytest.raises(FileNotFoundError, match="child tile missing"):
        build_parent_tile(tmp_path / "empty", parent, dict(list(children.items())[:3]))


def test_hold_freed_memory_takes_on_glibc():
    """The renderers' allocator settings take on glibc (twice, as each pool worker calls it again) and are
    skipped elsewhere; in a child process, so the test run's own allocator is left alone."""
    code = "from agplace.common.memory import hold_freed_memory as h; print(h(), h())"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    out = run.stdout.split()
    glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
    assert out == [str(glibc)] * 2


def test_previews_written(synthtown_tiny: Path):
    for seq in _sequences(synthtown_tiny):
        img = cv2.imread(str(synthtown_tiny / f"previews/{seq}.png"))
        assert img is not None and img.shape[1] == 768 and img.shape[0] > 256


def test_cli_help_and_errors(tmp_path: Path, synthtown_tiny: Path):
    env_cmd = [sys.executable, "-m", "datasets_tools", "synthtown"]
    out = subprocess.run(env_cmd + ["--help"], capture_output=True, text=True, check=True).stdout
    assert "--preset" in out and "tiny" in out and "KITTI-360" in out
    res = subprocess.run(env_cmd + ["--out", str(synthtown_tiny), "--seed", "3"], capture_output=True, text=True)
    assert res.returncode == 2 and str(synthtown_tiny) in res.stderr and "--force" in res.stderr


class _Touch:
    """A pool task writing its file; ``fail`` raises instead (module level, so a forked worker finds it)."""

    def __init__(self, path: Path, fail: bool = False) -> None:
        self.path, self.fail = path, fail

    def __call__(self) -> None:
        if self.fail:
            raise OSError(f"{self.path}: no space left on device")
        self.path.write_text("done")


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_task_stops_the_run_with_its_error(tmp_path: Path, workers: int):
    """The task's own error reaches the caller, with or without a pool, and the tasks queued after it are
    dropped rather than run to the end first."""
    run_all = importlib.import_module("datasets_tools.synthtown.generate")._run_all
    tasks = [_Touch(tmp_path / f"{k}.txt", fail=k == 3) for k in range(400)]
    with pytest.raises(OSError, match="3.txt: no space left"):
        for _ in run_all(tasks, workers):
            pass
    done = len(list(tmp_path.glob("*.txt")))
    assert 3 <= done < 200
