"""The camera image projected onto the road plane: a bird's-eye raster in the tile's frame.

A camera image and a north-up aerial tile are related by the vehicle's heading, which the camera does not
see: a network that is given only the image (a failed LiDAR) has to guess the rotation between what it
sees and the map. With the camera's calibration and its height above the road, every pixel below the
horizon has a place on the ground; resampling the image there (inverse perspective mapping) gives a raster
with the tile's axes, scale and centre, rotated north-up with the frame's heading like the LiDAR cloud
(``north_up``), so the rotation is given, as it is for the cloud. Ground seen 5-13 m ahead lands where a
tile shows it; what stands above the road (facades, cars) is smeared outwards, as in any such projection.

The projection is a homography (a plane seen by a pinhole camera) and is applied with
``cv2.warpPerspective``; raster pixels that the camera does not see (behind or beside it, above the
horizon) are filled with the ImageNet mean, which normalises to zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from agplace.common.kitti360_calibration import read_calib_file, read_cam_to_pose, read_vehicle_from_pose

from .manifest import DatasetError
from .transforms import IMAGENET_MEAN, to_tensor

MIN_DEPTH_M = 0.5
"""Raster pixels whose ground point is nearer than this in front of the camera are left unseen."""
UNSEEN_RGB = np.round(IMAGENET_MEAN * 255).astype(np.uint8)
"""The colour of unseen raster pixels: the ImageNet mean, zero once normalised."""


@dataclass(frozen=True)
class CameraCalibration:
    """A pinhole camera on the vehicle.

    Args:
        K: [3, 3] intrinsics for an image of ``image_size``.
        image_size: (width, height) in pixels of the images ``K`` is for; other sizes are scaled.
        cam_to_vehicle: [4, 4] camera (x right, y down, z forward) to the vehicle frame (x forward, y left,
            z up, origin at the pose origin; :mod:`agplace.common.vehicle_frame`), as the calibration gives
            it (:func:`kitti360_camera` reads it).
        height: the camera's height above the road, metres.
    """

    K: tuple
    image_size: tuple[int, int]
    cam_to_vehicle: tuple
    height: float

    def __post_init__(self) -> None:
        if np.asarray(self.K).shape != (3, 3) or np.asarray(self.cam_to_vehicle).shape != (4, 4):
            raise ValueError("CameraCalibration needs K [3, 3] and cam_to_vehicle [4, 4]")
        if not self.height > 0:
            raise ValueError(f"the camera's height above the road must be positive, got {self.height}")

    @staticmethod
    def make(K: np.ndarray, image_size: tuple[int, int], cam_to_vehicle: np.ndarray,
             height: float) -> CameraCalibration:
        """From arrays (stored as nested tuples, so the transform stays hashable and picklable)."""
        return CameraCalibration(tuple(map(tuple, np.asarray(K, float))), (int(image_size[0]), int(image_size[1])),
                                 tuple(map(tuple, np.asarray(cam_to_vehicle, float))), float(height))

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """K [3, 3] for an image of ``width`` x ``height`` (the calibration's K scaled per axis)."""
        k = np.array(self.K, float)
        sx, sy = width / self.image_size[0], height / self.image_size[1]
        k[0] *= sx
        k[1] *= sy
        # pixel centres: a pixel's centre at (u + 0.5) scales as a length
        k[0, 2] = (self.K[0][2] + 0.5) * sx - 0.5
        k[1, 2] = (self.K[1][2] + 0.5) * sy - 0.5
        return k


def kitti360_camera(source_root: Path | str, height: float, camera: str = "00") -> CameraCalibration:
    """The perspective camera ``image_<camera>`` of a raw log in the KITTI-360 layout (synthtown's too):
    ``calibration/perspective.txt`` (P_rect, S_rect: the rectified images' intrinsics and size) and
    ``calibration/calib_cam_to_pose.txt``. The rectifying rotation R_rect is applied to the mounting, and the
    pose frame's axes are read from image_00's mounting (KITTI-360's pose frame is x forward, y right, z
    down; :func:`agplace.common.kitti360_calibration.read_vehicle_from_pose`)."""
    cal = Path(source_root) / "calibration"
    persp, to_pose = cal / "perspective.txt", cal / "calib_cam_to_pose.txt"
    for p in (persp, to_pose):
        if not p.is_file():
            raise DatasetError(f"{p}: missing; the camera's ground-plane view (data.camera_view: bev) needs "
                               "the KITTI-360 calibration of the source root")
    try:
        entries = read_calib_file(persp)
        P = entries[f"P_rect_{camera}"].reshape(3, 4)
        size = entries[f"S_rect_{camera}"].reshape(2)
    except KeyError as e:
        raise DatasetError(f"{persp}: no {e.args[0]} entry") from None
    except ValueError as e:  # no entries, or an entry of the wrong length
        raise DatasetError(f"{persp}: {e}") from None
    r_rect = entries.get(f"R_rect_{camera}", np.eye(3).reshape(-1)).reshape(3, 3)
    rect_to_cam = np.eye(4)
    rect_to_cam[:3, :3] = r_rect.T  # R_rect turns the unrectified camera frame into the rectified one
    try:
        cam_to_vehicle = read_vehicle_from_pose(source_root) @ read_cam_to_pose(to_pose, f"image_{camera}") @ rect_to_cam
    except ValueError as e:
        raise DatasetError(str(e)) from None
    return CameraCalibration.make(P[:, :3], (int(size[0]), int(size[1])), cam_to_vehicle, height)


@dataclass(frozen=True)
class GroundPlaneTransform:
    """Camera image -> normalised bird's-eye raster [3, size, size] of the road plane around the vehicle.

    The raster is centred on the pose origin (the GNSS position a tile is centred on) and covers
    ``2 x half_width`` metres; with ``north_up`` its rows run south and its columns east, like a tile, else
    the vehicle's forward direction is up. Called as ``transform(image [H, W, 3] uint8, yaw)``.

    Args:
        camera: the calibration and the camera's height above the road.
        size: raster side in pixels.
        half_width: half the raster's side in metres (the tile's footprint: tile_crop x metres_per_pixel / 2).
        north_up: rotate with the frame's heading (ENU yaw: 0 = east, counter-clockwise).
    """

    camera: CameraCalibration
    size: int
    half_width: float
    north_up: bool = True

    bird_eye = True
    """The raster has the tile's frame: a symmetry of the square turns it as it turns a tile."""

    def __post_init__(self) -> None:
        if self.size < 1 or not self.half_width > 0:
            raise ValueError(f"ground-plane raster needs size >= 1 and half_width > 0, got {self.size}, "
                             f"{self.half_width}")

    def raster_to_vehicle(self, yaw: float | None) -> np.ndarray:
        """[4, 3]: raster pixel (col, row, 1) -> homogeneous vehicle-frame point (forward, left, up, 1) on the
        road under it (pixel centres at col + 0.5, row + 0.5)."""
        m = 2.0 * self.half_width / self.size
        to_en = np.array([[m, 0.0, 0.5 * m - self.half_width],  # column -> east
                          [0.0, -m, self.half_width - 0.5 * m]])  # row -> south
        if self.north_up:
            if yaw is None or not np.isfinite(yaw):
                raise ValueError(f"a north-up ground-plane view needs the frame's heading, got yaw={yaw}")
            co, si = np.cos(yaw), np.sin(yaw)
            rot = np.array([[co, si], [-si, co]])  # (east, north) -> (forward, left)
        else:
            rot = np.array([[0.0, 1.0], [-1.0, 0.0]])  # forward up, left to the left
        z = np.array(self.camera.cam_to_vehicle)[2, 3] - self.camera.height
        return np.vstack([rot @ to_en, [0.0, 0.0, z], [0.0, 0.0, 1.0]])

    def _pixels(self) -> np.ndarray:
        """[size * size, 3] raster pixels (col, row, 1), row-major."""
        r, c = np.meshgrid(np.arange(self.size, dtype=float), np.arange(self.size, dtype=float), indexing="ij")
        return np.stack([c.ravel(), r.ravel(), np.ones(c.size)], 1)

    def ground_points(self, yaw: float | None) -> np.ndarray:
        """[size * size, 3] vehicle-frame points on the road under each raster pixel's centre (row-major)."""
        return (self._pixels() @ self.raster_to_vehicle(yaw).T)[:, :3]

    def homography(self, width: int, height: int, yaw: float | None) -> tuple[np.ndarray, np.ndarray]:
        """(H [3, 3]: raster pixel (col, row, 1) -> homogeneous image pixel, seen [size, size] bool: the
        ground point lies at least MIN_DEPTH_M in front of the camera) for an image of ``width`` x ``height``."""
        vehicle_to_cam = np.linalg.inv(np.array(self.camera.cam_to_vehicle))
        to_cam = vehicle_to_cam[:3] @ self.raster_to_vehicle(yaw)  # [3, 3]: (col, row, 1) -> camera point
        depth = (self._pixels() @ to_cam[2]).reshape(self.size, self.size)
        return self.camera.intrinsics(width, height) @ to_cam, depth > MIN_DEPTH_M

    def raster(self, img: np.ndarray, yaw: float | None) -> np.ndarray:
        """[H, W, 3] uint8 image -> [size, size, 3] uint8 raster (unseen pixels: the ImageNet mean)."""
        h, seen = self.homography(img.shape[1], img.shape[0], yaw)
        out = cv2.warpPerspective(img, h, (self.size, self.size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(map(float, UNSEEN_RGB)))
        out[~seen] = UNSEEN_RGB
        return out

    def __call__(self, img: np.ndarray, yaw: float | None = None) -> torch.Tensor:
        return to_tensor(self.raster(img, yaw))
