"""Every pose-frame consumer under KITTI-360's published calibration, synthtown's and a pose frame that is the
vehicle frame itself, and the official kitti360scripts loaders as the judges of what synthtown writes.

Each calibration is paired with what is known of its pose frame (KITTI-360's published numbers: x forward,
y right, z down; synthtown writes the same; the third is x forward, y left, z up). A scene is made in the
vehicle frame and seen through each calibration by that knowledge; the consumers, which read the axes from
the calibration, must give the same road-plane raster, the same LiDAR points above the ground and the same
north-up cloud for all three.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers.kitti360_published import CAM_TO_POSE, VEHICLE_FROM_POSE, matrix, write_published_calibration

from agplace.baselines.geometric import GeometricParams, Grid, kitti360_lidar_to_vehicle, rasterise
from agplace.common.vehicle_frame import vehicle_from_pose
from agplace.data import AGDataModule
from agplace.data.calibration import lidar_axes
from agplace.data.ground_plane import GroundPlaneTransform, kitti360_camera
from agplace.data.transforms import IMAGENET_MEAN, PointTransform
from datasets_tools.kitti360_format import (
    cam0_to_world_path,
    format_matrix_line,
    poses_path,
    read_calib_file,
    read_cam0_to_world,
    read_cam_to_pose,
    read_cam_to_velo,
    read_oxts,
    read_poses,
    read_vehicle_from_pose,
)
from datasets_tools.synthtown.sensors import POSE_FROM_VEHICLE, Rig

ROAD_Z = -0.95  # the road plane in the vehicle frame (the pose origin above the road)
FLU = np.eye(4)


def _write_flu_calibration(root: Path) -> Path:
    """A calibration whose pose frame is the vehicle frame (x forward, y left, z up), synthtown's rig."""
    rig = Rig(image_size=(704, 188))
    cal = root / "calibration"
    cal.mkdir(parents=True)
    (cal / "calib_cam_to_pose.txt").write_text(format_matrix_line("image_00", rig.cam_to_vehicle[:3]) + "\n")
    (cal / "calib_cam_to_velo.txt").write_text(format_matrix_line(None, rig.cam_to_velo[:3]) + "\n")
    p = np.concatenate([rig.K, np.zeros((3, 1))], 1)
    (cal / "perspective.txt").write_text(format_matrix_line("P_rect_00", p) + "\n"
                                         + format_matrix_line("S_rect_00", np.array(rig.image_size)) + "\n")
    return root


@pytest.fixture(params=["kitti360", "synthtown", "flu"])
def calibrated(request, synthtown_tiny, tmp_path) -> tuple[Path, np.ndarray]:
    """(a root with a calibration/ folder, the true vehicle-from-pose transform of its pose frame)."""
    if request.param == "kitti360":
        return write_published_calibration(tmp_path), VEHICLE_FROM_POSE
    if request.param == "synthtown":
        return synthtown_tiny, POSE_FROM_VEHICLE  # a half turn about x is its own inverse
    return _write_flu_calibration(tmp_path), FLU


def _true_camera(root: Path, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K [3, 3], rectified image_00 -> vehicle [4, 4] by the known pose frame, (width, height))."""
    entries = read_calib_file(root / "calibration/perspective.txt")
    k = entries["P_rect_00"].reshape(3, 4)[:, :3]
    rect = np.eye(4)
    if "R_rect_00" in entries:
        rect[:3, :3] = entries["R_rect_00"].reshape(3, 3).T
    size = tuple(int(v) for v in entries["S_rect_00"])
    return k, truth @ read_cam_to_pose(root / "calibration/calib_cam_to_pose.txt") @ rect, size


def _true_lidar(root: Path, truth: np.ndarray) -> np.ndarray:
    """Velodyne -> vehicle [4, 4] by the known pose frame."""
    cal = root / "calibration"
    return truth @ read_cam_to_pose(cal / "calib_cam_to_pose.txt") @ np.linalg.inv(read_cam_to_velo(cal / "calib_cam_to_velo.txt"))


def test_the_pose_frame_is_read_from_the_calibration(calibrated):
    root, truth = calibrated
    np.testing.assert_array_equal(read_vehicle_from_pose(root), truth)


def test_a_camera_that_does_not_say_which_way_is_up_is_refused(tmp_path):
    cal = tmp_path / "calibration"
    cal.mkdir()
    sideways = CAM_TO_POSE["image_02"]  # KITTI-360's left fisheye: it looks along the pose's -y
    (cal / "calib_cam_to_pose.txt").write_text("image_00: " + " ".join(map(str, sideways)) + "\n")
    with pytest.raises(ValueError, match=r"calib_cam_to_pose.txt: image_00: the camera looks along the pose's -y"):
        read_vehicle_from_pose(tmp_path)
    c, s = math.cos(math.radians(45)), math.sin(math.radians(45))
    tilted = np.array([[0, -s, c], [1, 0, 0], [0, c, s]]) @ np.eye(3)  # forward camera pitched 45 degrees
    m = np.eye(4)
    m[:3, :3] = tilted
    with pytest.raises(ValueError, match="degrees from the nearest pose axis"):
        vehicle_from_pose(m)


@pytest.mark.parametrize("yaw", [0.0, 2.2])
@pytest.mark.parametrize("fwd_left", [(8.0, 2.5), (10.0, -3.0)])
def test_the_road_plane_raster_is_the_same_under_each_calibration(calibrated, yaw, fwd_left):
    """A 1 m disc on the road, painted where the camera sees it (rays cast through the known pose frame),
    lands in the raster cell of its east/north offset: not mirrored, not on the other side of the camera."""
    root, truth = calibrated
    k, cam_to_vehicle, (w, h) = _true_camera(root, truth)
    height = cam_to_vehicle[2, 3] - ROAD_Z
    tf = GroundPlaneTransform(kitti360_camera(root, height), 64, 12.8, north_up=True)
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T @ cam_to_vehicle[:3, :3].T
    t = (ROAD_Z - cam_to_vehicle[2, 3]) / rays[..., 2]
    road = cam_to_vehicle[:2, 3] + t[..., None] * rays[..., :2]
    road[t <= 0] = np.nan
    p = np.array(fwd_left)
    img = np.zeros((h, w, 3), np.uint8)
    img[np.linalg.norm(road - p, axis=-1) <= 0.5] = 255
    out = tf.raster(img, yaw).astype(int).sum(-1)
    out[out == int(np.round(IMAGENET_MEAN * 255).sum())] = 0  # unseen
    rows, cols = np.nonzero(out >= 3 * 128)
    assert len(rows) >= 3
    c, s = math.cos(yaw), math.sin(yaw)
    east, north = c * p[0] - s * p[1], s * p[0] + c * p[1]
    m = 2 * 12.8 / 64
    assert abs((cols.mean() + 0.5) * m - 12.8 - east) <= 0.6 * m
    assert abs(12.8 - (rows.mean() + 0.5) * m - north) <= 0.6 * m


def _scene() -> np.ndarray:
    """[N, 3] vehicle-frame points: the road on a 0.5 m lattice and three posts up to 4 m, at cell centres."""
    g = np.arange(-11.75, 12.0, 0.5)
    x, y = np.meshgrid(g, g)
    road = np.stack([x.ravel(), y.ravel(), np.full(x.size, ROAD_Z)], 1)
    posts = [np.stack([np.full(40, px), np.full(40, py), ROAD_Z + np.linspace(0.1, 4.0, 40)], 1)
             for px, py in ((6.25, 2.25), (-3.75, 7.25), (2.25, -8.75))]
    return np.concatenate([road, *posts])


def _to_sensor(points: np.ndarray, sensor_to_vehicle: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(sensor_to_vehicle)
    return points @ inv[:3, :3].T + inv[:3, 3]


@pytest.mark.parametrize("yaw", [0.3, -1.9])
def test_the_lidar_points_above_the_ground_are_the_same_under_each_calibration(calibrated, yaw):
    """The geometric baseline's raster (height band above the estimated ground, north-up) of a scan seen
    through the calibration equals the raster of the scene in the vehicle frame."""
    root, truth = calibrated
    scene = _scene()
    scan = _to_sensor(scene, _true_lidar(root, truth))
    params = GeometricParams()
    grid = Grid.make(0.1, 256, 256, params)
    want = rasterise(scene, yaw, grid, params)
    got = rasterise(scan, yaw, grid, params, lidar_to_vehicle=kitti360_lidar_to_vehicle(root))
    assert want.sum() >= 3  # the posts show, the road does not
    np.testing.assert_array_equal(got, want)


def test_the_north_up_cloud_is_the_same_under_each_calibration(calibrated):
    """The loader's cloud (its axes turned by the calibration, then north-up) is the scene seen from the
    LiDAR's position, north-up, whichever way the LiDAR's axes lie."""
    root, truth = calibrated
    lidar = _true_lidar(root, truth)
    scene = _scene()
    scan = _to_sensor(scene, lidar).astype(np.float32)
    yaw = 0.8
    got = PointTransform(max_range=100.0, north_up=True, to_vehicle=lidar_axes(root))(scan, yaw).numpy()
    c, s = math.cos(yaw), math.sin(yaw)
    rel = scene - lidar[:3, 3]
    want = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_the_published_lidar_is_turned_and_synthtowns_is_left_alone(ag_tiny, synthtown_tiny, tmp_path):
    """KITTI-360's Velodyne is not exactly aligned with its vehicle frame (about a degree): the loader turns
    it; synthtown's is aligned to the file's precision: left unrotated, bit for bit."""
    r = lidar_axes(write_published_calibration(tmp_path))
    assert r is not None
    angle = math.degrees(math.acos((np.trace(np.array(r)) - 1) / 2))
    assert 0.1 < angle < 5.0
    assert lidar_axes(synthtown_tiny) is None
    dm = AGDataModule(str(ag_tiny), north_up=True, num_workers=0, check_files=False)
    dm.setup("fit")
    assert dm.point_tf.to_vehicle is None
    dm = AGDataModule(str(ag_tiny), north_up=True, num_workers=0, check_files=False, source_root=str(tmp_path))
    dm.setup("fit")
    np.testing.assert_array_equal(np.array(dm.point_tf.to_vehicle), np.array(r))


# ------------------------------------------------------------------ the official devkit as the judge

def _sequences(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "data_poses").iterdir())


def test_the_official_calibration_loaders_read_synthtown(synthtown_tiny):
    pytest.importorskip("kitti360scripts")
    from kitti360scripts.devkits.commons.loadCalibration import (
        loadCalibrationCameraToPose,
        loadCalibrationRigid,
        loadPerspectiveIntrinsic,
    )

    cal = synthtown_tiny / "calibration"
    mounts = loadCalibrationCameraToPose(str(cal / "calib_cam_to_pose.txt"))
    assert sorted(mounts) == ["image_00", "image_01", "image_02", "image_03"]
    for name, m in mounts.items():
        np.testing.assert_array_equal(m, read_cam_to_pose(cal / "calib_cam_to_pose.txt", name))
    np.testing.assert_array_equal(loadCalibrationRigid(str(cal / "calib_cam_to_velo.txt")),
                                  read_cam_to_velo(cal / "calib_cam_to_velo.txt"))
    persp = loadPerspectiveIntrinsic(str(cal / "perspective.txt"))
    cam = kitti360_camera(synthtown_tiny, 1.65)
    np.testing.assert_array_equal(persp["P_rect_00"][:3, :3], np.array(cam.K))
    np.testing.assert_array_equal(persp["R_rect_00"], np.eye(3))
    # the stereo pair: image_01 the baseline to the right, its P_rect_01 carrying -fx x baseline
    rig = Rig(image_size=cam.image_size)
    baseline = mounts["image_01"][:3, 3] - mounts["image_00"][:3, 3]
    np.testing.assert_allclose(baseline, [0.0, rig.stereo_baseline, 0.0], atol=1e-12)  # +y: right
    assert persp["P_rect_01"][0, 3] == pytest.approx(-cam.K[0][0] * rig.stereo_baseline)
    # the fisheyes look to the sides: image_02 along the pose's -y (left), image_03 along +y
    assert mounts["image_02"][1, 2] == pytest.approx(-1.0) and mounts["image_03"][1, 2] == pytest.approx(1.0)


def test_the_official_camera_poses_put_synthtowns_camera_where_it_is(synthtown_tiny):
    """kitti360scripts' CameraPerspective (poses.txt x calib_cam_to_pose x inv(R_rect)) gives cam0_to_world.txt,
    a camera at its height above the road, looking level along the frame's heading, its image's down axis
    the world's down."""
    pytest.importorskip("kitti360scripts")
    from kitti360scripts.helpers.project import CameraPerspective

    road = json.loads((synthtown_tiny / "synthtown.json").read_text())["world_frame"]["road_altitude_m"]
    rig = Rig(image_size=(64, 32))
    for seq in _sequences(synthtown_tiny):
        cam = CameraPerspective(str(synthtown_tiny), seq=seq, cam_id=0)
        frames, cam0 = read_cam0_to_world(synthtown_tiny / cam0_to_world_path(seq))
        assert frames.tolist() == read_poses(synthtown_tiny / poses_path(seq))[0].tolist()
        for f, m in zip(frames.tolist(), cam0):
            np.testing.assert_allclose(cam.cam2world[f], m, atol=1e-6)
            assert m[2, 3] - road == pytest.approx(rig.imu_height + rig.cam_in_vehicle[2], abs=1e-6)
            np.testing.assert_allclose(m[:3, 1], [0.0, 0.0, -1.0], atol=1e-9)  # image down = world down
            yaw = read_oxts(synthtown_tiny / f"data_poses/{seq}/oxts/data/{f:010d}.txt")[5]
            np.testing.assert_allclose(m[:3, 2], [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-6)


def test_oxts_through_the_official_conversion_give_poses_txt(synthtown_tiny):
    """KITTI-360's OXTS-to-pose conversion followed by its postprocessPoses (a half turn about x) gives
    synthtown's poses.txt. The package on the index does not ship devkits/convertOxtsPose (only the
    repository has it), so this is its documented formula: Mercator at the scale of the origin's latitude
    (a lake in Karlsruhe, 48.9843445 N 8.4295857 E), R = Rz(yaw) Ry(pitch) Rx(roll), then P diag(1, -1, -1)."""
    pytest.importorskip("kitti360scripts")
    assert importlib.util.find_spec("kitti360scripts.devkits.convertOxtsPose") is None  # said above
    er, lat0, lon0 = 6378137.0, 48.9843445, 8.4295857
    scale = math.cos(math.radians(lat0))

    def mercator(lat, lon):
        return scale * lon * math.pi * er / 180, scale * er * math.log(math.tan((90 + lat) * math.pi / 360))

    ox, oy = mercator(lat0, lon0)
    for seq in _sequences(synthtown_tiny):
        frames, poses = read_poses(synthtown_tiny / poses_path(seq))
        for f, pose in zip(frames.tolist(), poses):
            lat, lon, alt, roll, pitch, yaw = read_oxts(synthtown_tiny / f"data_poses/{seq}/oxts/data/{f:010d}.txt")[:6]
            cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                                      math.cos(yaw), math.sin(yaw))
            rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
            ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
            rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
            converted = np.eye(4)
            converted[:3, :3] = rz @ ry @ rx
            tx, ty = mercator(lat, lon)
            converted[:3, 3] = [tx - ox, ty - oy, alt]
            post = converted @ np.diag([1.0, -1.0, -1.0, 1.0])  # postprocessPoses: (R P^T)^T
            np.testing.assert_allclose(post[:3, :3], pose[:3, :3], atol=1e-7)
            np.testing.assert_allclose(post[:3, 3], pose[:3, 3], atol=1e-4)
    # the pose frame the conversion gives is KITTI-360's published one: image_00 above the IMU at -z
    assert read_cam_to_pose(synthtown_tiny / "calibration/calib_cam_to_pose.txt")[2, 3] < 0
    assert matrix(CAM_TO_POSE["image_00"])[2, 3] < 0
