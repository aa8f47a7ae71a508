"""nuScenes' LIDAR_TOP is mounted a quarter turn from the ego frame (its x points to the car's left on the
fixture, as its calibrated_sensor says): the reader gives each scene's mounting, the build records it in
meta.json, and the loader's clouds and the geometric baseline (evaluation, re-ranking, ``verify
--alignment``) work in the vehicle's axes with it. A dataset built before the mounting was recorded is
refused rather than read in the LiDAR's axes."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.fixtures_raw import NUSC_KEY_POINTS, NUSC_LIDAR_CALIB, write_nuscenes

from agplace.baselines.geometric import (
    GeometricParams,
    Grid,
    frame_rasters,
    rasterise,
    resolve_lidar_to_vehicle,
)
from agplace.data.datasets import GroundDataset
from agplace.data.manifest import DatasetError, load_ag_dataset
from agplace.data.transforms import ImageTransform, PointTransform
from datasets_tools.build import BuildConfig, build
from datasets_tools.fetch import FetchPolicy
from datasets_tools.readers import read_frames
from datasets_tools.readers.nuscenes import transform_matrix
from datasets_tools.sources import LocalSource
from datasets_tools.verify import alignment, verify

MINI = {"version": "v1.0-mini"}
QUIET = {"progress": False, "log": lambda *a: None}
# the fixture's LIDAR_TOP: 1 m forward, 2 m up, turned 90 degrees about z (LiDAR x -> vehicle y)
MOUNTING = transform_matrix(*NUSC_LIDAR_CALIB)


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    write_nuscenes(root)
    return root


def _tiles(folder: Path, frames, size: int) -> LocalSource:
    """A local zoom-20 pyramid with every tile the frames' crops need (a grey gradient)."""
    folder.mkdir(parents=True)
    source = LocalSource(20, size, folder)
    tile = cv2.imencode(".png", np.tile(np.arange(256, dtype=np.uint8)[:, None, None], (1, 256, 3)))[1].tobytes()
    plan = source.plan(np.array([f.lat for f in frames]), np.array([f.lon for f in frames]), "roadmap")
    for r in plan.iter_requests():
        Path(r.url).parent.mkdir(parents=True, exist_ok=True)
        Path(r.url).write_bytes(tile)
    return source


@pytest.fixture(scope="module")
def built(nusc, tmp_path_factory):
    """A nuScenes-AG dataset of the fixture (keyframe clouds read in place, road-map tiles)."""
    tmp = tmp_path_factory.mktemp("nusc-ag")
    res = read_frames("nuscenes", nusc, **MINI)
    out = tmp / "ag"
    cfg = BuildConfig(dataset="nuscenes", root=nusc, out=out, maptypes=["roadmap"], size=64)
    build(cfg, res, _tiles(tmp / "tiles", res.frames, 64), FetchPolicy(), None, **QUIET)
    return out


def _meta_edited(built: Path, tmp_path: Path, edit) -> Path:
    out = tmp_path / "ag"
    shutil.copytree(built, out)
    meta = json.loads((out / "meta.json").read_text())
    edit(meta)
    (out / "meta.json").write_text(json.dumps(meta))
    return out


def test_the_reader_gives_each_scenes_lidar_calibration(nusc):
    res = read_frames("nuscenes", nusc, **MINI)
    scenes = {f.seq for f in res.frames}
    assert set(res.lidar_to_vehicle) == scenes and len(scenes) == 2
    for seq in scenes:
        np.testing.assert_allclose(res.lidar_to_vehicle[seq], MOUNTING, rtol=0, atol=1e-12)
    # by hand: LiDAR x is the vehicle's +y (left), LiDAR y its -x, the sensor 1 m ahead and 2 m up
    np.testing.assert_allclose(MOUNTING, [[0, -1, 0, 1], [1, 0, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]], atol=1e-12)


def test_a_scene_whose_lidar_calibration_changes_skips_the_frames_that_differ(nusc, tmp_path):
    root = tmp_path / "nuscenes"
    shutil.copytree(nusc, root)
    path = root / "v1.0-mini" / "calibrated_sensor.json"
    table = json.loads(path.read_text())
    other = dict(next(r for r in table if r["token"] == "cs-LIDAR_TOP"), token="cs-LIDAR_TOP-moved",
                 translation=[1.5, 0.0, 2.0])
    path.write_text(json.dumps([*table, other]))
    sd_path = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(sd_path.read_text())
    for r in rows:
        if r["token"] == "sd-0-1-LIDAR_TOP":
            r["calibrated_sensor_token"] = other["token"]
    sd_path.write_text(json.dumps(rows))
    res = read_frames("nuscenes", root, **MINI)
    why = {(s.seq, s.frame): s.reason for s in res.skipped}
    assert "calibration differs from the one of the scene's first keyframe" in why[("scene-0061", 1)]
    assert ("scene-0061", 0) in {(f.seq, f.frame) for f in res.frames}
    np.testing.assert_allclose(res.lidar_to_vehicle["scene-0061"], MOUNTING, atol=1e-12)


def test_the_build_records_it_and_the_loader_turns_the_cloud_into_the_vehicles_axes(built):
    meta = json.loads((built / "meta.json").read_text())
    ds = load_ag_dataset(built)
    assert set(meta["lidar_to_vehicle"]) == {f.seq for f in ds.frames}
    f = ds.frames[0]
    np.testing.assert_allclose(f.lidar_to_vehicle, MOUNTING, atol=1e-12)
    assert verify(built).problems == []
    pts = GroundDataset([f], ImageTransform(16), PointTransform(max_range=1e9))[0]["points"].numpy()
    # the scan's points (5, 0, 0) and (-3, 4, 1) in the LiDAR frame: 5 m to the car's left, and 4 m behind
    # and 3 m right of the sensor; centred on the sensor, so the mounting's offset is not added
    want = NUSC_KEY_POINTS[:, :3] @ MOUNTING[:3, :3].T
    np.testing.assert_allclose(pts[:, :3], want, atol=1e-5)
    np.testing.assert_allclose(pts[0, :3], [0.0, 5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(pts[:, 3], NUSC_KEY_POINTS[:, 3])  # the intensity rides along
    # north-up follows from the vehicle's axes: heading east (yaw 0) puts the car's left to the north
    up = PointTransform(max_range=1e9, north_up=True)(NUSC_KEY_POINTS, 0.0, MOUNTING[:3, :3]).numpy()
    np.testing.assert_allclose(up[0, :2], [0.0, 5.0], atol=1e-5)


def test_a_nuscenes_dataset_without_its_mounting_is_refused(built, tmp_path):
    old = _meta_edited(built, tmp_path, lambda m: m.pop("lidar_to_vehicle"))
    with pytest.raises(DatasetError, match=r"meta.json: a nuscenes dataset without 'lidar_to_vehicle'.*rebuild"):
        load_ag_dataset(old)
    assert any("without 'lidar_to_vehicle'" in p for p in verify(old, progress=False).problems)


@pytest.mark.parametrize("bad, message", [
    ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "not a finite 4 x 4 matrix"),
    ([[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rigid transform"),
    ([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rigid transform"),  # a mirror
    ([[1, 0, 0, math.nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a finite 4 x 4 matrix"),
    ("up", "not a 4 x 4 matrix of numbers"),
])
def test_a_bad_mounting_names_meta_json_and_the_sequence(built, tmp_path, bad, message):
    ds = _meta_edited(built, tmp_path, lambda m: m["lidar_to_vehicle"].update({"scene-0061": bad}))
    with pytest.raises(DatasetError, match=rf"meta.json: lidar_to_vehicle\['scene-0061'\]: {message}"):
        load_ag_dataset(ds)
    assert any(message in p for p in verify(ds, progress=False).problems)


def test_a_sequence_missing_from_the_mountings_is_refused(built, tmp_path):
    ds = _meta_edited(built, tmp_path, lambda m: m["lidar_to_vehicle"].pop("scene-0061"))
    with pytest.raises(DatasetError, match=r"manifest.csv:2: sequence 'scene-0061' has no LiDAR mounting"):
        load_ag_dataset(ds)
    assert any("for sequence(s) scene-0061 of the manifest" in p for p in verify(ds, progress=False).problems)


def test_the_geometric_baseline_uses_each_frames_mounting(built):
    ds = load_ag_dataset(built)
    frames = ds.frames
    to_vehicle, said = resolve_lidar_to_vehicle("auto", ds.source_root, frames)
    assert isinstance(to_vehicle, list) and len(to_vehicle) == len(frames)
    assert said.startswith("each sequence's calibration in meta.json (2 sequences; the first: LiDAR +1.00 m forward")
    params = GeometricParams(z_min=-10.0, z_max=10.0, raster_blur=0.0)
    grid = Grid.make(0.5, 64, 64, params)
    rasters = frame_rasters(frames, grid, params, lidar_to_vehicle=to_vehicle)
    for f, r in zip(frames, rasters):
        want = rasterise(NUSC_KEY_POINTS, f.yaw, grid, params, lidar_to_vehicle=MOUNTING)
        np.testing.assert_array_equal(r, want)
    # given explicitly, the user's choice wins over the frames' own
    assert resolve_lidar_to_vehicle("none", ds.source_root, frames)[0] is None
    np.testing.assert_array_equal(resolve_lidar_to_vehicle([0.5, 0.0], ds.source_root, frames)[0][:3, :3], np.eye(3))
    # the LiDAR's own axes would put the scan a quarter turn away: not the same raster
    assert not np.array_equal(rasters[0], rasterise(NUSC_KEY_POINTS, frames[0].yaw, grid, params))
    with pytest.raises(ValueError, match="2 LiDAR mountings for 1 frames"):
        frame_rasters(frames[:1], grid, params, lidar_to_vehicle=to_vehicle[:2])


def test_verify_alignment_says_which_mounting_it_used(built):
    report = alignment(built, search_m=2.0, min_structure_m=0.0, progress=False)
    assert report.lidar_to_vehicle.startswith("each sequence's calibration in meta.json")
