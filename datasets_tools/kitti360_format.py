"""Readers and writers for the KITTI-360 raw file formats (poses, OXTS, timestamps, calibration).

Layout (docs/architecture.md section 2), relative to a dataset root::

    data_2d_raw/<seq>/image_00/data_rect/<frame:010>.png     + image_00/timestamps.txt
    data_3d_raw/<seq>/velodyne_points/data/<frame:010>.bin   + velodyne_points/timestamps.txt
    data_poses/<seq>/poses.txt                               frame index + 3x4 row-major IMU-to-world
    data_poses/<seq>/oxts/data/<frame:010>.txt               30 OXTS values; oxts/timestamps.txt
    data_poses/<seq>/cam0_to_world.txt                       frame index + 4x4 row-major rectified image_00
    calibration/calib_cam_to_pose.txt, calib_cam_to_velo.txt, perspective.txt

Frames (KITTI-360's documentation and its devkit; docs/architecture.md, "Frames"): ``poses.txt`` maps the
IMU/GNSS frame (x forward, y right, z down) to the world (scaled Mercator, z = altitude, up); the cameras
are x right, y down, z forward; the Velodyne is x forward, y left, z up. Code does not assume these: it
reads them from the calibration (:func:`read_vehicle_from_pose`, :func:`read_lidar_to_vehicle`).
"""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

# the calibration files are read by agplace too: defined there, one of the formats here
from agplace.common.kitti360_calibration import CAM_TO_POSE_FILE as CAM_TO_POSE_FILE
from agplace.common.kitti360_calibration import CAM_TO_VELO_FILE as CAM_TO_VELO_FILE
from agplace.common.kitti360_calibration import FORWARD_CAMERA as FORWARD_CAMERA
from agplace.common.kitti360_calibration import PERSPECTIVE_FILE as PERSPECTIVE_FILE
from agplace.common.kitti360_calibration import format_matrix_line as format_matrix_line
from agplace.common.kitti360_calibration import read_calib_file as read_calib_file
from agplace.common.kitti360_calibration import read_cam_to_pose as read_cam_to_pose
from agplace.common.kitti360_calibration import read_cam_to_velo as read_cam_to_velo
from agplace.common.kitti360_calibration import read_lidar_to_vehicle as read_lidar_to_vehicle
from agplace.common.kitti360_calibration import read_vehicle_from_pose as read_vehicle_from_pose
from agplace.common.lidar import KITTI_BIN_VALUES

OXTS_FIELDS = ["lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode"]
assert len(OXTS_FIELDS) == 30



def image_path(seq: str, frame: int, camera: str = "image_00") -> str:
    return f"data_2d_raw/{seq}/{camera}/data_rect/{frame:010d}.png"


def velodyne_path(seq: str, frame: int) -> str:
    return f"data_3d_raw/{seq}/velodyne_points/data/{frame:010d}.bin"


def oxts_path(seq: str, frame: int) -> str:
    return f"data_poses/{seq}/oxts/data/{frame:010d}.txt"


def poses_path(seq: str) -> str:
    return f"data_poses/{seq}/poses.txt"


def cam0_to_world_path(seq: str) -> str:
    return f"data_poses/{seq}/cam0_to_world.txt"


def format_timestamp(t: datetime) -> str:
    """KITTI timestamp line: ``2013-05-28 08:46:02.990000000`` (nanosecond digits)."""
    return t.strftime("%Y-%m-%d %H:%M:%S.") + f"{t.microsecond:06d}000"


def parse_timestamp(line: str) -> datetime:
    date, frac = line.strip().rsplit(".", 1)
    return datetime.strptime(f"{date}.{frac[:6]}", "%Y-%m-%d %H:%M:%S.%f")


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_STAMP = re.compile(r"([0-9]{4}-[0-9]{2}-[0-9]{2} [0-9]{2}:[0-9]{2}:[0-9]{2})\.([0-9]+)")


class TimestampSeconds:
    """``parse_timestamp(line)`` read as UTC, in seconds since the epoch (``datetime.timestamp()``'s float),
    with each distinct whole second parsed once: a 10 Hz log shares it between ten lines. Lines not in the
    plain ``YYYY-MM-DD HH:MM:SS.fff...`` form go through :func:`parse_timestamp` itself (its errors too)."""

    def __init__(self) -> None:
        self._us: dict[str, int] = {}  # "YYYY-MM-DD HH:MM:SS" -> microseconds since the epoch

    def __call__(self, line: str) -> float:
        m = _STAMP.fullmatch(line.strip())
        if m is None:
            return parse_timestamp(line).replace(tzinfo=UTC).timestamp()
        whole = self._us.get(m[1])
        if whole is None:
            try:
                delta = datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S").replace(tzinfo=UTC) - _EPOCH
            except ValueError:
                return parse_timestamp(line).replace(tzinfo=UTC).timestamp()  # raises its own error
            whole = self._us[m[1]] = delta // timedelta(microseconds=1)
        # timedelta.total_seconds(): the integer microseconds over 10**6, one correctly rounded division
        return (whole + int(m[2][:6].ljust(6, "0"))) / 10**6


def _format_indexed(frames: np.ndarray, matrices: np.ndarray, rows: int) -> str:
    """One line per frame: its index and the first ``rows`` rows of its 4x4 matrix, row-major."""
    return "".join(f"{int(f)} " + " ".join(f"{v:.9f}" for v in np.asarray(m)[:rows, :4].reshape(-1)) + "\n"
                   for f, m in zip(frames, matrices))


def _read_indexed(path: Path | str, rows: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """A file of :func:`_format_indexed` lines -> (frame indices [N] int64, matrices [N, 4, 4] float64)."""
    path = Path(path)
    try:
        data = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: not a KITTI-360 {what} file ({e})") from e
    if data.shape[1] != 1 + 4 * rows:
        raise ValueError(f"{path}: expected {1 + 4 * rows} columns (frame + {rows}x4 matrix), found {data.shape[1]}")
    out = np.tile(np.eye(4), (len(data), 1, 1))
    out[:, :rows, :4] = data[:, 1:].reshape(-1, rows, 4)
    return data[:, 0].astype(np.int64), out


def format_poses(frames: np.ndarray, poses: np.ndarray) -> str:
    """``poses.txt`` text: one line per frame, its index and the 3x4 row-major pose."""
    return _format_indexed(frames, poses, 3)


def format_cam0_to_world(frames: np.ndarray, cam0_to_world: np.ndarray) -> str:
    """``cam0_to_world.txt`` text: one line per frame, its index and the 4x4 row-major transform from the
    rectified image_00 to the world (KITTI-360's layout)."""
    return _format_indexed(frames, cam0_to_world, 4)


def read_cam0_to_world(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """``cam0_to_world.txt`` -> (frame indices [N] int64, transforms [N, 4, 4] float64)."""
    return _read_indexed(path, 4, "cam0_to_world")


def read_poses(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """``poses.txt`` -> (frame indices [N] int64, poses [N, 4, 4] float64)."""
    return _read_indexed(path, 3, "poses")


def format_oxts(values: np.ndarray | list[float]) -> str:
    values = list(values)
    if len(values) != 30:
        raise ValueError(f"an OXTS packet has 30 values, got {len(values)}")
    out = []
    for name, v in zip(OXTS_FIELDS, values):
        if name in ("navstat", "numsats", "posmode", "velmode", "orimode"):
            out.append(str(int(v)))
        elif name in ("lat", "lon"):
            out.append(f"{v:.12f}")
        else:
            out.append(f"{v:.9g}")
    return " ".join(out) + "\n"


def read_oxts(path: Path | str) -> np.ndarray:
    """One OXTS file -> [30] float64 (lat, lon, alt, roll, pitch, yaw, ...)."""
    path = Path(path)
    fields = path.read_text().split()
    if len(fields) != 30:
        raise ValueError(f"{path}: an OXTS packet has 30 values, found {len(fields)}")
    try:
        return np.array([float(v) for v in fields])
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric OXTS value ({e})") from e


def read_velodyne(path: Path | str) -> np.ndarray:
    """A Velodyne ``.bin`` -> [N, 4] float32 (x, y, z, reflectance) in the sensor frame (the layout of
    :mod:`agplace.common.lidar`)."""
    path = Path(path)
    n_bytes = path.stat().st_size
    if n_bytes % (4 * KITTI_BIN_VALUES):  # on bytes: np.fromfile would drop a trailing partial value unseen
        raise ValueError(f"{path}: {n_bytes} bytes is not a whole number of {4 * KITTI_BIN_VALUES}-byte points "
                         "(x, y, z, reflectance)")
    return np.fromfile(path, dtype=np.float32).reshape(-1, KITTI_BIN_VALUES)
