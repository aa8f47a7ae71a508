"""Loading raw samples with clear errors: camera images, LiDAR clouds, aerial tiles.

Every error names the file and the problem (missing, corrupt PNG, wrong LiDAR layout, empty or all-NaN
cloud), so a bad file in a large dataset is found at once.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class SampleError(ValueError):
    """A raw file that cannot be used; the message names the file."""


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

    KITTI-360 / synthtown ``.bin``: float32 x 4; nuScenes ``.pcd.bin``: float32 x 5 (the ring index is
    dropped). Non-finite points are dropped; a cloud with no finite point is an error.
    """
    if not path.is_file():
        raise SampleError(f"{path}: LiDAR file missing")
    raw = np.fromfile(path, dtype=np.float32)
    width = 5 if path.name.endswith(".pcd.bin") else 4
    if raw.size == 0:
        raise SampleError(f"{path}: empty point cloud")
    if raw.size % width:
        raise SampleError(f"{path}: {raw.size} float32 values is not a multiple of {width} per point")
    pts = raw.reshape(-1, width)[:, :4]
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise SampleError(f"{path}: no finite point (all NaN/inf)")
    return np.ascontiguousarray(pts)
