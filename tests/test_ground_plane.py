"""The camera's bird's-eye view of the road plane (agplace.data.ground_plane)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agplace.data import AGDataModule, DatasetError
from agplace.data.datasets import GroundDataset, TrainPairDataset, dihedral_image, dihedral_tile
from agplace.data.ground_plane import CameraCalibration, GroundPlaneTransform, kitti360_camera
from agplace.data.transforms import IMAGENET_MEAN
from datasets_tools.synthtown.sensors import Rig

RIG = Rig(image_size=(704, 188))
HEIGHT = RIG.imu_height + RIG.cam_in_vehicle[2]  # the camera above the road


def _camera() -> CameraCalibration:
    return CameraCalibration.make(RIG.K, RIG.image_size, RIG.cam_to_vehicle, HEIGHT)


def _road_under_pixels(width: int = 704, height: int = 188) -> np.ndarray:
    """[h, w, 2] (forward, left) vehicle-frame road point that each image pixel sees (NaN above the horizon):
    rays cast through the pixel centres and cut with the road plane, independently of any homography."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    d_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(RIG.K).T
    d = d_cam @ RIG.cam_to_vehicle[:3, :3].T
    o = RIG.cam_to_vehicle[:3, 3]
    t = (-RIG.imu_height - o[2]) / d[..., 2]
    xy = o[:2] + t[..., None] * d[..., :2]
    xy[t <= 0] = np.nan
    return xy


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.1])
@pytest.mark.parametrize("fwd_left", [(9.0, 0.0), (7.0, 3.0), (11.0, -5.0)])
def test_a_road_mark_lands_in_its_raster_cell(yaw, fwd_left):
    """A bright spot painted where a road point appears in the image lands in the raster cell of that point's
    east/north offset (north-up: column east, row south)."""
    size, half = 64, 12.8
    tf = GroundPlaneTransform(_camera(), size, half, north_up=True)
    p = np.array(fwd_left)
    img = np.zeros((188, 704, 3), np.uint8)
    img[np.linalg.norm(_road_under_pixels() - p, axis=-1) <= 0.5] = 255  # a 1 m disc painted on the road
    out = tf.raster(img, yaw).astype(int).sum(-1)
    out[out == int(np.round(IMAGENET_MEAN * 255).sum())] = 0  # unseen
    assert out.max() >= 3 * 200
    rows, cols = np.nonzero(out >= 3 * 128)
    row, col = rows.mean(), cols.mean()
    c, s = np.cos(yaw), np.sin(yaw)
    east, north = c * p[0] - s * p[1], s * p[0] + c * p[1]
    m = 2 * half / size
    assert abs((col + 0.5) * m - half - east) <= 0.5 * m
    assert abs(half - (row + 0.5) * m - north) <= 0.5 * m


def test_forward_up_without_north_up():
    tf = GroundPlaneTransform(_camera(), 64, 12.8, north_up=False)
    pts = tf.ground_points(None).reshape(64, 64, 3)
    assert pts[0, 32, 0] > 12 and pts[63, 32, 0] < -12  # top row ahead, bottom row behind
    assert pts[32, 0, 1] > 12 and pts[32, 63, 1] < -12  # left column to the left
    np.testing.assert_allclose(pts[..., 2], -RIG.imu_height, atol=1e-9)  # on the road


def test_unseen_ground_is_the_mean_and_normalises_to_zero():
    """Behind the camera nothing is seen: those raster pixels are the ImageNet mean, zero once normalised."""
    tf = GroundPlaneTransform(_camera(), 32, 12.8, north_up=True)
    img = np.full((188, 704, 3), 200, np.uint8)
    x = tf(img, np.pi / 2)  # heading north: the southern half of the raster is behind
    assert x.shape == (3, 32, 32)
    assert torch.all(x[:, 20:, :].abs() < 0.02)
    assert torch.all(x[:, 2:6, 14:18].abs() > 0.5)  # ahead, a few metres: seen


def test_a_quarter_turn_of_the_heading_turns_the_raster_like_a_tile():
    """The raster is in the tile's frame: a heading turned by 90 degrees counter-clockwise gives the raster
    turned as dihedral_tile turns a tile (symmetry 1), so the symmetry augmentation turns it like a tile."""
    tf = GroundPlaneTransform(_camera(), 48, 12.8, north_up=True)
    img = np.random.default_rng(0).integers(0, 255, (188, 704, 3), dtype=np.uint8)
    a = tf(img, 0.3)
    b = tf(img, 0.3 + np.pi / 2)
    assert torch.allclose(b, dihedral_tile(a, 1), atol=0.05)
    assert torch.equal(dihedral_image(a, 5, bird_eye=True), dihedral_tile(a, 5))
    assert not torch.equal(dihedral_image(a, 1, bird_eye=True), a)  # quarter turns turn it, unlike the image


def test_intrinsics_scale_with_the_image():
    cam = _camera()
    k = cam.intrinsics(352, 94)
    assert k[0, 0] == pytest.approx(RIG.K[0, 0] / 2) and k[1, 1] == pytest.approx(RIG.K[1, 1] / 2)
    # the image centre stays the centre
    assert k[0, 2] == pytest.approx((352 - 1) / 2) and k[1, 2] == pytest.approx((94 - 1) / 2)


def test_kitti360_calibration_of_synthtown(synthtown_tiny):
    cam = kitti360_camera(synthtown_tiny, HEIGHT)
    tiny_rig = Rig(image_size=cam.image_size)
    np.testing.assert_allclose(np.array(cam.K), tiny_rig.K, atol=1e-3)
    np.testing.assert_allclose(np.array(cam.cam_to_vehicle), tiny_rig.cam_to_vehicle, atol=1e-6)
    with pytest.raises(DatasetError, match="perspective.txt"):
        kitti360_camera(synthtown_tiny / "nowhere", HEIGHT)


def test_missing_calibration_is_a_dataset_error_at_setup(ag_tiny, tmp_path):
    """A source root without its calibration stops setup with one DatasetError naming the file (train.py
    prints it as one line)."""
    dm = AGDataModule(str(ag_tiny), camera_view="bev", camera_height=HEIGHT, north_up=True, num_workers=0,
                      check_files=False, source_root=str(tmp_path))
    with pytest.raises(DatasetError, match=r"calibration/perspective\.txt: missing"):
        dm.setup("fit")
    (tmp_path / "calibration").mkdir()
    (tmp_path / "calibration" / "perspective.txt").write_text("P_rect_00: 1 2 3\n")
    (tmp_path / "calibration" / "calib_cam_to_pose.txt").write_text("image_00: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match="perspective.txt"):
        kitti360_camera(tmp_path, HEIGHT)


def test_datamodule_bev_view(ag_tiny):
    with pytest.raises(ValueError, match="camera_height"):
        AGDataModule(str(ag_tiny), camera_view="bev")
    with pytest.raises(ValueError, match="camera_view"):
        AGDataModule(str(ag_tiny), camera_view="fisheye")
    dm = AGDataModule(str(ag_tiny), camera_view="bev", camera_height=HEIGHT, north_up=True, augment_symmetry=True,
                      tile_crop=256, tile_resize=32, num_workers=0, check_files=False)
    dm.setup("fit")
    assert dm.image_tf.bird_eye
    item = GroundDataset(dm.frames["train"], dm.image_tf, dm.point_tf)[0]
    assert item["images"].shape == (3, 32, 32)
    assert (item["images"].abs() > 0.05).float().mean() > 0.1  # the road ahead is seen
    # the training pair turns the raster with its tiles
    torch.manual_seed(0)
    pairs = TrainPairDataset(dm.ground("train"), dm.train_tiles, augment=True)
    ground = dm.ground("train")[0]["images"]
    for _ in range(8):
        torch.manual_seed(_)
        k = int(torch.randint(8, ()))
        torch.manual_seed(_)
        got = pairs[0]["images"]
        assert torch.equal(got, dihedral_tile(ground, k))
