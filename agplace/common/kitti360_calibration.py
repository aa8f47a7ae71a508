"""The KITTI-360 calibration files, read where the vehicle's axes are needed: by the dataset tools'
readers and synthtown (through :mod:`datasets_tools.kitti360_format`) and by agplace's camera ground-plane
view, LiDAR mounting and geometric baseline. Conventions come from these files, never from assumptions:
the pose frame's axes from image_00's mounting, the Velodyne's from ``calib_cam_to_velo.txt``
(docs/architecture.md, "Frames")."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .vehicle_frame import vehicle_from_pose

CAM_TO_POSE_FILE = "calibration/calib_cam_to_pose.txt"
CAM_TO_VELO_FILE = "calibration/calib_cam_to_velo.txt"
PERSPECTIVE_FILE = "calibration/perspective.txt"
FORWARD_CAMERA = "image_00"
"""The forward-looking perspective camera whose mounting says which pose axis is up."""


def format_matrix_line(key: str | None, m: np.ndarray) -> str:
    vals = " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64).reshape(-1))
    return f"{key}: {vals}" if key else vals


def read_calib_file(path: Path | str) -> dict[str, np.ndarray]:
    """A ``key: v v v`` calibration file -> {key: float array}; non-numeric entries are skipped."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in vals.split()])
        except ValueError:
            continue  # e.g. "calib_time: 09-Jan-2012 14:00:00"
    if not out:
        raise ValueError(f"{path}: no calibration entries found")
    return out


def read_cam_to_pose(path: Path | str, camera: str = "image_00") -> np.ndarray:
    """``calib_cam_to_pose.txt`` -> 4x4 camera-to-IMU transform of ``camera``."""
    entries = read_calib_file(path)
    if camera not in entries or entries[camera].size != 12:
        raise ValueError(f"{path}: no 12-value entry for {camera}")
    m = np.eye(4)
    m[:3, :4] = entries[camera].reshape(3, 4)
    return m


def read_cam_to_velo(path: Path | str) -> np.ndarray:
    """``calib_cam_to_velo.txt`` (12 numbers, one line) -> 4x4 camera-to-Velodyne transform."""
    path = Path(path)
    vals = path.read_text().split()
    if len(vals) != 12:
        raise ValueError(f"{path}: expected 12 values, found {len(vals)}")
    m = np.eye(4)
    m[:3, :4] = np.array([float(v) for v in vals]).reshape(3, 4)
    return m


def read_vehicle_from_pose(root: Path | str) -> np.ndarray:
    """[4, 4] pose frame -> vehicle frame (x forward, y left, z up) of a KITTI-360 layout under ``root``,
    read from image_00's mounting in ``calibration/calib_cam_to_pose.txt``
    (:func:`agplace.common.vehicle_frame.vehicle_from_pose`); ValueError naming the file otherwise."""
    path = Path(root) / CAM_TO_POSE_FILE
    return _vehicle_from_mounting(path, read_cam_to_pose(path, FORWARD_CAMERA))  # its errors name the file


def _vehicle_from_mounting(path: Path, mounting: np.ndarray) -> np.ndarray:
    try:
        return vehicle_from_pose(mounting)
    except ValueError as e:
        raise ValueError(f"{path}: {FORWARD_CAMERA}: {e}") from None


def read_lidar_to_vehicle(root: Path | str) -> np.ndarray | None:
    """[4, 4] Velodyne -> vehicle frame (x forward, y left, z up, origin at the pose origin) of a KITTI-360
    layout under ``root``: ``vehicle_from_pose @ calib_cam_to_pose @ inv(calib_cam_to_velo)``; None when
    either calibration file is absent."""
    root = Path(root)
    to_pose, to_velo = root / CAM_TO_POSE_FILE, root / CAM_TO_VELO_FILE
    if not (to_pose.is_file() and to_velo.is_file()):
        return None
    mounting = read_cam_to_pose(to_pose, FORWARD_CAMERA)
    return _vehicle_from_mounting(to_pose, mounting) @ mounting @ np.linalg.inv(read_cam_to_velo(to_velo))
