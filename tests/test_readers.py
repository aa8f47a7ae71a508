"""GNSS readers (KITTI-360 / synthtown, nuScenes, RobotCar) on fixtures written in the real formats."""

from __future__ import annotations

import logging
import math
import shutil
from datetime import UTC, timedelta

import numpy as np
import pytest
import utm
from helpers.fixtures_raw import (
    KITTI_SEQ_OXTS,
    KITTI_SEQ_POSES,
    NUSC_MISSING,
    NUSC_SCENES,
    ROBOTCAR_MAIN,
    ROBOTCAR_SMALL,
    write_kitti360,
    write_nuscenes,
    write_robotcar,
)
from pyproj import Geod, Transformer
from scipy.spatial.transform import Rotation

from datasets_tools.frames import FRAME_COLUMNS, FrameRecord, ReadResult
from datasets_tools.readers import READERS, read_frames, reader_options
from datasets_tools.readers._common import RawFrame, finish
from datasets_tools.readers.nuscenes import REFERENCE_COORDINATES, keyframe_files

SPHERE = Geod(a=6378137.0, b=6378137.0)  # the nuScenes devkit's sphere


def angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def check_common(result: ReadResult, root) -> None:
    """The contract every reader keeps: sorted, one zone, paths exist, UTM round trip, no zeros."""
    assert result.frames, "no frames"
    keys = [(f.seq, f.frame) for f in result.frames]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    assert len({f.utm_zone for f in result.frames}) == 1
    for f in result.frames:
        assert isinstance(f, FrameRecord) and tuple(f.as_row()) == FRAME_COLUMNS
        assert (root / f.image).is_file() and not f.image.startswith("/")
        assert f.lidar == "" or (root / f.lidar).is_file()
        assert all(math.isfinite(v) for v in (f.timestamp, f.lat, f.lon, f.alt, f.yaw))
        assert (f.lat, f.lon) != (0.0, 0.0) and -math.pi <= f.yaw < math.pi
        lat, lon = utm.to_latlon(f.utm_e, f.utm_n, int(f.utm_zone[:-1]), f.utm_zone[-1], strict=False)
        assert abs(lat - f.lat) < 1e-6 and abs(lon - f.lon) < 1e-6


def by_key(result: ReadResult) -> dict:
    return {(f.seq, f.frame): f for f in result.frames}


def skips(result: ReadResult) -> dict:
    return {(s.seq, s.frame): s.reason for s in result.skipped}


# ----------------------------------------------------------------------------------------------- registry
def test_registry_and_unknown_dataset(tmp_path):
    assert set(READERS) == {"kitti360", "synthtown", "nuscenes", "robotcar"}
    assert READERS["synthtown"] is READERS["kitti360"]
    with pytest.raises(ValueError, match=r"'waymo'.*kitti360, nuscenes, robotcar, synthtown"):
        read_frames("waymo", tmp_path)
    with pytest.raises(ValueError, match=r"robotcar reader: unknown option\(s\) tolerance; .*tolerance_s=0.1"):
        read_frames("robotcar", tmp_path, tolerance=0.2)
    assert reader_options(READERS["nuscenes"]) == {
        "version": "v1.0-trainval", "camera": "CAM_FRONT", "panorama_height": 192,
        "panorama_cameras": "CAM_FRONT_LEFT,CAM_FRONT,CAM_FRONT_RIGHT,CAM_BACK_LEFT,CAM_BACK,CAM_BACK_RIGHT",
        "panorama_format": "jpg", "lidar_sweeps": 1, "lidar_min_distance": 1.0, "locations": "",
        "positions": "devkit", "check_files": True}


def test_one_zone_per_region():
    """Frames straddling a zone border share the first frame's zone; another continent gets its own."""
    raws = [RawFrame("a", 0, 0.0, 48.9, 5.99, 0.0, 0.0, "i", ""),
            RawFrame("a", 1, 1.0, 48.9, 6.01, 0.0, 0.0, "i", ""),
            RawFrame("b", 0, 2.0, 1.29, 103.78, 0.0, 4.0, "i", "")]
    res = finish(raws, [])
    assert [f.utm_zone for f in res.frames] == ["31U", "31U", "48N"]
    assert res.frames[2].yaw == pytest.approx(4.0 - 2 * math.pi)
    bad = finish([RawFrame("a", 0, 0.0, math.nan, 8.0, 0.0, 0.0, "i", "", "x.txt"),
                  RawFrame("a", 1, 0.0, 49.0, 8.0, math.nan, 0.0, "i", "")], [])
    assert not bad.frames
    reasons = [s.reason for s in bad.skipped]
    assert reasons == ["x.txt: GNSS position missing or not finite", "alt is not finite"]


# ----------------------------------------------------------------------------------------------- KITTI-360
def test_synthtown_oxts_and_poses_routes_agree(synthtown_tiny):
    oxts = read_frames("synthtown", synthtown_tiny)
    poses = read_frames("kitti360", synthtown_tiny, prefer="poses")
    assert not oxts.skipped and not poses.skipped
    check_common(oxts, synthtown_tiny)
    assert [(f.seq, f.frame) for f in oxts.frames] == [(f.seq, f.frame) for f in poses.frames]
    a = np.array([[f.lat, f.lon, f.alt, f.yaw] for f in oxts.frames])
    b = np.array([[f.lat, f.lon, f.alt, f.yaw] for f in poses.frames])
    assert np.abs(a[:, :2] - b[:, :2]).max() < 1e-9  # degrees; measured ~5e-13
    assert np.abs(a[:, 2] - b[:, 2]).max() < 1e-6
    # yaw: the OXTS files carry 9 significant digits ("%.9g"), so ~5e-9 rad is the files' own precision
    assert angle_diff(a[:, 3], b[:, 3]).max() < 1e-8
    assert oxts.frames[0].utm_zone == "32U"
    t = [f.timestamp for f in oxts.frames if f.seq == oxts.frames[0].seq]
    assert np.all(np.diff(t) > 0) and 1.3e9 < t[0] < 1.4e9


@pytest.fixture(scope="module")
def kitti_raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti360")
    return root, write_kitti360(root)


def test_kitti360_handmade_oxts_route(kitti_raw):
    root, truth = kitti_raw
    res = read_frames("kitti360", root)
    check_common(res, root)
    got, why = by_key(res), skips(res)
    assert sorted(k for s, k in got if s == KITTI_SEQ_OXTS) == [0, 1, 7, 8, 9]
    assert "no pose" in why[(KITTI_SEQ_OXTS, 2)]
    assert "corrupt OXTS" in why[(KITTI_SEQ_OXTS, 3)] and "0000000003.txt" in why[(KITTI_SEQ_OXTS, 3)]
    assert "image file missing" in why[(KITTI_SEQ_OXTS, 4)] and "0000000004.png" in why[(KITTI_SEQ_OXTS, 4)]
    assert "(0, 0)" in why[(KITTI_SEQ_OXTS, 5)]
    assert "not finite" in why[(KITTI_SEQ_OXTS, 6)] and "0000000006.txt" in why[(KITTI_SEQ_OXTS, 6)]
    for k in (0, 1, 7, 8, 9):
        f, p = got[(KITTI_SEQ_OXTS, k)], truth["packets"][k]
        assert (f.lat, f.lon, f.alt) == pytest.approx(tuple(p[:3]), abs=1e-12)
        assert angle_diff(f.yaw, p[5]) < 1e-9
        expected_t = (truth["t0"] + timedelta(seconds=0.1 * k)).replace(tzinfo=UTC).timestamp()
        assert f.timestamp == pytest.approx(expected_t, abs=1e-6)
    # the same sequence through poses.txt: the pose-derived lat/lon against the OXTS packets
    poses = by_key(read_frames("kitti360", root, [KITTI_SEQ_OXTS], prefer="poses"))
    assert sorted(k for _, k in poses) == [0, 1, 3, 5, 6, 7, 8, 9]
    for k in (0, 1, 7, 8, 9):
        f, p = poses[(KITTI_SEQ_OXTS, k)], truth["packets"][k]
        assert abs(f.lat - p[0]) < 1e-10 and abs(f.lon - p[1]) < 1e-10 and angle_diff(f.yaw, p[5]) < 1e-8


def test_kitti360_poses_route_without_oxts_against_pyproj(kitti_raw):
    """No oxts/ folder: lat/lon from poses.txt, checked against EPSG:3857 (scaled by cos(origin lat))."""
    root, truth = kitti_raw
    res = read_frames("kitti360", root, [KITTI_SEQ_POSES])
    check_common(res, root)
    got = by_key(res)
    assert sorted(k for _, k in got) == [0, 1, 2, 3]
    assert "no timestamp line for frame 4" in skips(res)[(KITTI_SEQ_POSES, 4)]
    to_3857 = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True)
    s = math.cos(math.radians(48.9843445))
    ox, oy = to_3857.transform(8.4295857, 48.9843445)
    for k, (x, y, z, yaw) in truth["world"].items():
        if k == 4:
            continue
        lon, lat = to_3857.transform(ox + x / s, oy + y / s, direction="INVERSE")
        f = got[(KITTI_SEQ_POSES, k)]
        assert abs(f.lat - lat) < 1e-9 and abs(f.lon - lon) < 1e-9
        assert f.alt == pytest.approx(z) and angle_diff(f.yaw, yaw) < 1e-8


def test_kitti360_errors(kitti_raw, tmp_path):
    root, _ = kitti_raw
    available = f"available: {KITTI_SEQ_OXTS}, {KITTI_SEQ_POSES}"
    with pytest.raises(ValueError, match=rf"{root}.*drive_0042.*{available}"):
        read_frames("kitti360", root, ["2013_05_28_drive_0042_sync"])
    with pytest.raises(ValueError, match="prefer"):
        read_frames("kitti360", root, prefer="gps")
    with pytest.raises(FileNotFoundError, match="data_poses"):
        read_frames("kitti360", tmp_path)
    (tmp_path / "data_poses" / "seq_x").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="seq_x/poses.txt"):
        read_frames("kitti360", tmp_path)


# ----------------------------------------------------------------------------------------------- nuScenes
@pytest.fixture(scope="module")
def nusc_raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    return root, write_nuscenes(root)


def test_nuscenes_keyframes_latlon_yaw(nusc_raw):
    root, truth = nusc_raw
    res = read_frames("nuscenes", root, version="v1.0-mini")
    check_common(res, root)
    got, why = by_key(res), skips(res)
    assert sorted(got) == [("scene-0061", 0), ("scene-0061", 1), ("scene-0061", 2), ("scene-0103", 0)]
    assert "mars-base" in why[("scene-0999", 0)]
    assert NUSC_MISSING[2] in why[NUSC_MISSING[:2]] and "file missing" in why[NUSC_MISSING[:2]]
    worst = 0.0
    for (name, k), f in got.items():
        location, poses = NUSC_SCENES[name]
        x, y, z, _ = poses[k]
        ref_lat, ref_lon = REFERENCE_COORDINATES[location]
        azimuth = math.degrees(math.atan2(x, y))
        lon, lat, _back_azimuth = SPHERE.fwd(ref_lon, ref_lat, azimuth, math.hypot(x, y))
        worst = max(worst, abs(f.lat - lat), abs(f.lon - lon))
        # small-offset check, independent of any geodesic code: dlat = y / R, dlon = x / (R cos lat)
        assert f.lat == pytest.approx(ref_lat + math.degrees(y / 6378137.0), abs=1e-7)
        dlon = math.degrees(x / (6378137.0 * math.cos(math.radians(ref_lat))))
        assert f.lon == pytest.approx(ref_lon + dlon, abs=1e-7)
        assert f.alt == pytest.approx(z) and f.timestamp == pytest.approx(truth["stamps"][(name, k)] / 1e6)
        assert f.lidar.startswith("samples/LIDAR_TOP/") and f.lidar.endswith(".pcd.bin")
        assert f.image.startswith("samples/CAM_FRONT/")
        assert np.fromfile(root / f.lidar, np.float32).size % 5 == 0
    assert worst < 1e-9
    assert got[("scene-0061", 0)].yaw == pytest.approx(0.0, abs=1e-12)
    assert got[("scene-0061", 1)].yaw == pytest.approx(math.pi / 2, abs=1e-12)  # 90 deg about z
    assert got[("scene-0061", 2)].yaw == pytest.approx(-3 * math.pi / 4, abs=1e-12)
    assert got[("scene-0103", 0)].yaw == pytest.approx(1.0, abs=1e-12)
    assert {f.utm_zone for f in res.frames} == {"48N"}


def test_nuscenes_camera_option_and_tilted_quaternion(nusc_raw, tmp_path):
    root, _ = nusc_raw
    back = read_frames("nuscenes", root, ["scene-0103"], version="v1.0-mini", camera="CAM_BACK_LEFT")
    assert [f.frame for f in back.frames] == [0, 1]  # CAM_FRONT's missing file does not matter here
    assert back.frames[1].image.startswith("samples/CAM_BACK_LEFT/")
    assert back.frames[1].yaw == pytest.approx(-math.pi / 4, abs=1e-12)
    files = keyframe_files(root, "v1.0-mini")
    assert len(files[("scene-0061", 0)]) == 7
    assert files[("scene-0061", 0)]["CAM_BACK"].startswith("samples/CAM_BACK/")
    with pytest.raises(ValueError, match="CAM_FRONT, CAM_FRONT_LEFT.* or panorama"):
        read_frames("nuscenes", root, version="v1.0-mini", camera="CAM_TOP")
    with pytest.raises(ValueError, match="scene-7.*available: scene-0061"):
        read_frames("nuscenes", root, ["scene-7"], version="v1.0-mini")
    with pytest.raises(FileNotFoundError, match=r"v1.0-trainval[/\\]scene.json.*v1.0-mini"):
        read_frames("nuscenes", root)
    # heading of the rotated x axis with roll and pitch: intrinsic Z-Y-X (yaw 0.3, pitch 0.1, roll 0.05)
    from datasets_tools.readers.nuscenes import yaw_of_quaternion
    x, y, z, w = Rotation.from_euler("ZYX", [0.3, 0.1, 0.05]).as_quat()
    assert yaw_of_quaternion([w, x, y, z]) == pytest.approx(0.3, abs=1e-12)


def test_nuscenes_malformed_table(nusc_raw, tmp_path):
    root, _ = nusc_raw
    shutil.copytree(root / "v1.0-mini", tmp_path / "v1.0-mini")
    (tmp_path / "v1.0-mini" / "ego_pose.json").write_text('[{"token": "a", ')
    with pytest.raises(ValueError, match=r"ego_pose.json: malformed JSON"):
        read_frames("nuscenes", tmp_path, version="v1.0-mini")
    (tmp_path / "v1.0-mini" / "ego_pose.json").write_text('{"token": "a"}')
    with pytest.raises(ValueError, match=r"ego_pose.json: expected a list"):
        read_frames("nuscenes", tmp_path, version="v1.0-mini")


# ----------------------------------------------------------------------------------------------- RobotCar
@pytest.fixture(scope="module")
def robotcar_raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("robotcar")
    return root, write_robotcar(root)


def brute_nearest(ts, t):
    i = int(np.argmin(np.abs(np.asarray(ts) - t)))
    return i, abs(int(ts[i]) - int(t)) / 1e6


def test_robotcar_association(robotcar_raw, caplog):
    root, truth = robotcar_raw
    with caplog.at_level(logging.WARNING, logger="datasets_tools.readers.robotcar"):
        res = read_frames("robotcar", root)
    check_common(res, root)
    got, why = by_key(res), skips(res)
    expected_kept = 0
    for k, t in enumerate(truth["cam_t"]):
        key = (ROBOTCAR_MAIN, k)
        i, dt_ins = brute_nearest(truth["ins_t"], t)
        j, dt_lidar = brute_nearest(truth["lms_t"], t)
        if dt_ins > 0.1:
            assert "INS row within 0.1 s" in why[key]
        elif dt_lidar > 0.1:
            assert "no lms_front scan within 0.1 s" in why[key]
        elif i == truth["nan_row"]:
            assert "GNSS" in why[key] and "ins.csv" in why[key]
        else:
            expected_kept += 1
            f = got[key]
            assert f.timestamp == pytest.approx(t / 1e6, abs=1e-6)
            assert f.lat == pytest.approx(truth["lat"][i], abs=1e-10)
            assert f.lon == pytest.approx(truth["lon"][i], abs=1e-10)
            assert angle_diff(f.yaw, math.pi / 2 - truth["yaw_ned"][i]) < 1e-8
            assert f.image == f"{ROBOTCAR_MAIN}/stereo/centre/{t}.png"
            assert f.lidar == f"{ROBOTCAR_MAIN}/lms_front/{truth['lms_t'][j]}.bin"
            assert (f.image_format, f.lidar_format) == ("bayer_gbrg", "robotcar_lms_f64x3")
    assert expected_kept == sum(1 for s, _ in got if s == ROBOTCAR_MAIN) and expected_kept >= 30
    assert sum("lms_front" in r for r in why.values()) >= 2  # the LiDAR gap skipped some frames
    assert got[(ROBOTCAR_MAIN, 0)].yaw == pytest.approx(math.pi / 2, abs=1e-8)  # NED north -> ENU pi/2
    assert got[(ROBOTCAR_MAIN, 1)].yaw == pytest.approx(0.0, abs=1e-8)  # NED east -> ENU 0
    small = [f for f in res.frames if f.seq == ROBOTCAR_SMALL]
    assert len(small) == 3 and all(f.lidar == "" and f.lidar_format == "" for f in small)
    assert {f.utm_zone for f in res.frames} == {"30U"}
    assert any("not INS_SOLUTION_GOOD" in r.message for r in caplog.records)


def test_robotcar_options(robotcar_raw):
    root, truth = robotcar_raw
    every = read_frames("robotcar", root, [ROBOTCAR_MAIN], every=4, lidar="velodyne_left")
    frames = [f.frame for f in every.frames] + [s.frame for s in every.skipped]
    assert sorted(frames) == list(range(0, 41, 4))
    assert all(f.lidar.endswith(".bin") and "/velodyne_left/" in f.lidar for f in every.frames)
    assert {f.lidar_format for f in every.frames} == {"robotcar_velodyne_f32_4xN"}
    assert all(f.image.endswith(f"{truth['cam_t'][f.frame]}.png") for f in every.frames)
    none = read_frames("robotcar", root, [ROBOTCAR_MAIN], lidar="")
    assert all(f.lidar == "" for f in none.frames) and not any("scan" in s.reason for s in none.skipped)
    tight = read_frames("robotcar", root, [ROBOTCAR_MAIN], tolerance_s=0.001)
    assert len(tight.frames) < len(none.frames)
    good = read_frames("robotcar", root, [ROBOTCAR_MAIN], lidar="", good_ins_only=True)
    good_t = truth["ins_t"][truth["status"] == "INS_SOLUTION_GOOD"]  # rows 60-79 are INS_BAD_GPS_AGREEMENT
    far = [k for k, t in enumerate(truth["cam_t"][:40]) if brute_nearest(good_t, t)[1] > 0.1]
    assert len(far) >= 2
    for k in far:
        assert "no INS_SOLUTION_GOOD INS row" in skips(good)[(ROBOTCAR_MAIN, k)]
        assert (ROBOTCAR_MAIN, k) in by_key(none)
    assert set(by_key(good)) == set(by_key(none)) - {(ROBOTCAR_MAIN, k) for k in far}


def test_robotcar_errors(robotcar_raw, tmp_path):
    root, _ = robotcar_raw
    with pytest.raises(ValueError, match="2099-01-01.*available: 2014-12-09-13-21-02, 2015-02-03-08-45-10"):
        read_frames("robotcar", root, ["2099-01-01-00-00-00"])
    (tmp_path / "2014-01-01-00-00-00" / "stereo" / "centre").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"gps[/\\]ins.csv: missing"):
        read_frames("robotcar", tmp_path)
    (tmp_path / "2014-01-01-00-00-00" / "gps").mkdir()
    (tmp_path / "2014-01-01-00-00-00" / "gps" / "ins.csv").write_text("timestamp,northing,easting\n1,2,3\n")
    with pytest.raises(ValueError, match="ins.csv: not a RobotCar ins.csv, missing columns ins_status, lat"):
        read_frames("robotcar", tmp_path)
    with pytest.raises(ValueError, match="every"):
        read_frames("robotcar", root, every=0)


def test_robotcar_yaw_ned_to_enu_hand_values(tmp_path):
    """INS yaw is NED (0 north, clockwise); the manifest's is ENU (0 east, counter-clockwise), in
    [-pi, pi): north pi/2, east 0, south -pi/2, west -pi (the wrap), and the diagonals between."""
    from helpers.fixtures_raw import _touch, _write_ins

    ned = [0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 3 * math.pi / 4, -3 * math.pi / 4, -math.pi / 4,
           -math.pi, 2 * math.pi]
    enu = [math.pi / 2, 0.0, -math.pi / 2, -math.pi, math.pi / 4, -math.pi / 4, -3 * math.pi / 4, 3 * math.pi / 4,
           -math.pi / 2, math.pi / 2]  # N, E, S, W, NE, SE, SW, NW, S (as -pi), N (as 2 pi)
    t = 1547131046000000 + np.arange(len(ned)) * 20_000
    seq = "2019-01-10-11-46-21"
    _write_ins(tmp_path / seq / "gps" / "ins.csv", t, np.full(len(t), 51.76), np.full(len(t), -1.26), ned,
               ["INS_SOLUTION_GOOD"] * len(t))
    for ts in t:
        _touch(tmp_path / seq / "stereo" / "centre" / f"{ts}.png")
    res = read_frames("robotcar", tmp_path, lidar="")
    got = [f.yaw for f in res.frames]
    np.testing.assert_allclose(got, enu, atol=1e-8)
    # the heading as a direction: ENU (cos, sin) = (east, north) = NED (sin, cos)
    np.testing.assert_allclose(np.column_stack([np.cos(got), np.sin(got)]),
                               np.column_stack([np.sin(ned), np.cos(ned)]), atol=1e-8)


def test_robotcar_formats_are_recorded_per_frame(robotcar_raw):
    """The reader records how each frame's image and scan are stored, from the camera and sensor folders
    (never the suffix): the SDK's Bayer patterns, each LiDAR folder's layout, submaps with their scale."""
    from agplace.data.io import load_points

    root, truth = robotcar_raw
    one = [ROBOTCAR_MAIN]
    mono = read_frames("robotcar", root, one, camera="mono_left", lidar="")
    assert len(mono.frames) == len(truth["mono_t"]) and {f.image_format for f in mono.frames} == {"bayer_rggb"}
    assert {f.image_format for f in read_frames("robotcar", root, one, lidar="", demosaic="none").frames} == {""}
    assert {f.image_format for f in read_frames("robotcar", root, one, lidar="", demosaic="grbg").frames} == \
        {"bayer_grbg"}
    velo = read_frames("robotcar", root, one, lidar="velodyne_left")
    f = velo.frames[0]
    raw = np.fromfile(root / f.lidar, np.float32).reshape(4, -1).T  # the SDK's (4, N)
    np.testing.assert_array_equal(load_points(root / f.lidar, f.lidar_format), raw)
    ld = read_frames("robotcar", root, one, lidar="ldmrs")  # no such folder here: no scan, no format
    assert all(f.lidar == "" and f.lidar_format == "" for f in ld.frames)

    submaps = read_frames("robotcar", root, one, lidar="pointcloud_20m", lidar_format="submap_f64x3",
                          submap_scale=20, anchor="lidar")
    assert [f.frame for f in submaps.frames] == [0, 1, 2]
    for f, t in zip(submaps.frames, truth["submap_t"]):
        assert f.lidar == f"{ROBOTCAR_MAIN}/pointcloud_20m/{t}.bin" and f.timestamp == pytest.approx(t / 1e6)
        assert f.lidar_format == "submap_f64x3:scale=20.0" and f.image_format == "bayer_gbrg"
        i, _ = brute_nearest(truth["cam_t"], t)
        assert f.image == f"{ROBOTCAR_MAIN}/stereo/centre/{truth['cam_t'][i]}.png"
        pts = load_points(root / f.lidar, f.lidar_format)
        assert pts.shape == (4096, 4) and 10 < np.abs(pts[:, :3]).max() <= 20

    with pytest.raises(ValueError, match=r"velodyne_right: 64 raw Velodyne scans .*no binary ones.*velodyne.py"):
        read_frames("robotcar", root, one, lidar="velodyne_right")
    with pytest.raises(ValueError, match=r"lidar='pointcloud_20m': not a RobotCar sensor folder.*submap_f64x3"):
        read_frames("robotcar", root, one, lidar="pointcloud_20m")
    with pytest.raises(ValueError, match=r"submap_scale=<metres per stored unit>.*\[-1, 1\]"):
        read_frames("robotcar", root, one, lidar="pointcloud_20m", lidar_format="submap_f64x3")
    with pytest.raises(ValueError, match="submap_scale is for lidar_format=submap_f64x3, not robotcar_lms_f64x3"):
        read_frames("robotcar", root, one, submap_scale=20)
    with pytest.raises(ValueError, match=r"robotcar_velodyne_raw_png' \(not decoded"):
        read_frames("robotcar", root, one, lidar="velodyne_right", lidar_format="robotcar_velodyne_raw_png")
    with pytest.raises(ValueError, match=r"camera='images'.*pass demosaic="):
        read_frames("robotcar", root, one, camera="images")
    with pytest.raises(ValueError, match="demosaic='bayer'"):
        read_frames("robotcar", root, one, demosaic="bayer")
    with pytest.raises(ValueError, match="anchor='lidar' makes frames of the LiDAR scans"):
        read_frames("robotcar", root, one, lidar="", anchor="lidar")
    with pytest.raises(ValueError, match="anchor='radar'"):
        read_frames("robotcar", root, one, anchor="radar")


def _timestamp_lines(rng, n: int) -> list[str]:
    """KITTI timestamp lines at 10 Hz (nanosecond digits), and some in other forms: fewer digits, padded,
    a leap second, garbage, a T separator, a non-ASCII digit."""
    from datetime import datetime

    from datasets_tools.kitti360_format import format_timestamp

    t0 = datetime(2013, 5, 28, 23, 59, 58)
    lines = [format_timestamp(t0 + timedelta(microseconds=int(k * 100_000 + rng.integers(0, 999)))) for k in range(n)]
    odd = ["2013-05-28 08:46:02.99", "  2013-05-28 08:46:02.5  ", "2013-05-28 08:46:60.000000000", "garbage",
           "2013-05-28T08:46:02.100000000", "2013-05-28 08:46:02.1\u00b2", "2013-02-30 08:46:02.0", "2013-5-28 8:46:2.25",
           "2013-05-28 08:46:02.", "2013-05-28 08:46:02.1234567891234", "1969-12-31 23:59:59.999999"]
    for k, line in zip(rng.choice(n, len(odd), replace=False), odd):
        lines[k] = line
    return lines


def test_timestamp_seconds_equal_parse_timestamp():
    from datasets_tools.kitti360_format import TimestampSeconds, parse_timestamp

    seconds = TimestampSeconds()
    for line in _timestamp_lines(np.random.default_rng(0), 3000):
        try:
            want = parse_timestamp(line).replace(tzinfo=UTC).timestamp()
        except ValueError as e:
            with pytest.raises(ValueError) as got:
                seconds(line)
            assert str(got.value) == str(e), line
        else:
            assert seconds(line) == want, line


def test_kitti360_poses_route_equals_frame_by_frame(tmp_path):
    """A mid-sized poses.txt (5000 frames, two sequences) without OXTS: the reader (positions on arrays,
    memoised timestamps, UTM zone by zone on arrays) gives exactly what the frame-by-frame path gives."""
    from datasets_tools.frames import make_record
    from datasets_tools.geodesy import pose_to_oxts
    from datasets_tools.kitti360_format import (
        format_poses,
        image_path,
        parse_timestamp,
        poses_path,
        velodyne_path,
    )
    from datasets_tools.readers._common import wrap_angle

    rng = np.random.default_rng(7)
    expected, skipped = [], {}
    for s, n in enumerate((3000, 2000)):
        seq = f"2013_05_28_drive_{s:04d}_sync"
        yaw = rng.uniform(-4, 4, n)
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = (np.cos(yaw), -np.sin(yaw), np.sin(yaw),
                                                                          np.cos(yaw))
        poses[:, :3, 3] = np.stack([rng.uniform(-6000, 6000, n), rng.uniform(-6000, 6000, n),
                                    rng.uniform(100, 130, n)], 1)
        poses[rng.integers(n), 0, 3] = np.nan  # one position that is not finite
        (tmp_path / poses_path(seq)).parent.mkdir(parents=True)
        (tmp_path / poses_path(seq)).write_text(format_poses(np.arange(n), poses))
        poses = np.loadtxt(tmp_path / poses_path(seq))[:, 1:].reshape(-1, 3, 4)  # as written, 9 decimals
        lines = _timestamp_lines(rng, n - 5)  # the last five frames have no timestamp line
        stamps = tmp_path / f"data_poses/{seq}/oxts/timestamps.txt"
        stamps.parent.mkdir(parents=True)
        stamps.write_text("\n".join(lines) + "\n")
        for k in range(n):
            try:
                t = parse_timestamp(lines[k]).replace(tzinfo=UTC).timestamp() if k < len(lines) else None
            except ValueError:
                t = None
            lat, lon, alt, _, _, yaw_k = pose_to_oxts(np.vstack([poses[k], [0, 0, 0, 1]]))
            if t is None or not (math.isfinite(lat) and math.isfinite(lon)):
                skipped[(seq, k)] = True
                continue
            expected.append((seq, k, t, lat, lon, alt, wrap_angle(yaw_k), image_path(seq, k), velodyne_path(seq, k)))
    zone = utm.from_latlon(expected[0][3], expected[0][4])[2:]
    expected = [make_record(*row, zone=zone) for row in expected]
    res = read_frames("kitti360", tmp_path, check_files=False)
    assert res.frames == expected  # every field exactly, UTM included
    assert {(s.seq, s.frame) for s in res.skipped} == set(skipped)
    assert len(res.frames) > 4900
