"""Loading raw samples with clear errors: camera images, LiDAR clouds, aerial tiles.

Every error names the file and the problem (missing, corrupt PNG, wrong LiDAR layout, empty or all-NaN
cloud), so a bad file in a large dataset is found at once.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from agplace.common.lidar import values_per_point


class SampleError(ValueError):
    """A raw file that cannot be used; the message names the file."""


def error_line(exc: BaseException) -> str:
    """One line for a user-facing error. An error raised in a DataLoader worker comes back with the
    worker's traceback in its message ("Caught SampleError in DataLoader worker process 0. Original
    Traceback ..."): its last line, the original message, is kept."""
    text = str(exc).strip()
    if "Original Traceback" in text:
        last = text.splitlines()[-1]
        name = type(exc).__name__
        text = last.split(f"{name}: ", 1)[1] if f"{name}: " in last else last
    return " ".join(text.split()) or type(exc).__name__


def load_rgb(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB."""
    if not path.is_file():
        raise SampleError(f"{path}: image missing")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SampleError(f"{path}: not a decodable image (corrupt or truncated)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_points(path: Path) -> np.ndarray:
    """A LiDAR scan -> [N, 4] float32 (x, y, z, intensity) in the sensor frame.

    The layout comes from the file's name (:mod:`agplace.common.lidar`): KITTI-360 / synthtown ``.bin``
    float32 x 4; nuScenes ``.pcd.bin`` float32 x 5 (the ring index is dropped). A file that is not a whole
    number of points is an error (a truncated scan), so is one with no finite point; other non-finite
    points are dropped.
    """
    if not path.is_file():
        raise SampleError(f"{path}: LiDAR file missing")
    width = values_per_point(path)
    n_bytes = path.stat().st_size
    if n_bytes == 0:
        raise SampleError(f"{path}: empty point cloud")
    if n_bytes % (4 * width):  # checked on bytes: np.fromfile silently drops a trailing partial value
        raise SampleError(f"{path}: {n_bytes} bytes is not a whole number of {4 * width}-byte points "
                          f"({width} float32 each): truncated or not a LiDAR scan")
    raw = np.fromfile(path, dtype=np.float32)
    pts = raw.reshape(-1, width)[:, :4]
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise SampleError(f"{path}: no finite point (all NaN/inf)")
    return np.ascontiguousarray(pts)
