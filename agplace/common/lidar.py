"""LiDAR scan files: how many float32 values each point holds, told by the file's name.

The one definition of the layouts: :func:`agplace.data.io.load_points` reads every scan by it (training,
evaluation, the geometric baseline and ``datasets_tools verify`` all load scans through it), and
``datasets_tools.kitti360_format.read_velodyne`` checks KITTI-360 scans with it.

- KITTI-360 / synthtown ``.bin``: float32 x 4 (x, y, z, reflectance), :data:`KITTI_BIN_VALUES`;
- nuScenes ``.pcd.bin``: float32 x 5 (x, y, z, intensity, ring index), :data:`NUSCENES_PCD_BIN_VALUES`.

Every other name, RobotCar's ``.bin`` and ``.png`` scans included, is read with the KITTI-360 layout.
"""

from __future__ import annotations

from pathlib import Path

KITTI_BIN_VALUES = 4
NUSCENES_PCD_BIN_VALUES = 5


def values_per_point(path: Path | str) -> int:
    """Float32 values per point of the scan at ``path`` (see the module docstring)."""
    return NUSCENES_PCD_BIN_VALUES if Path(path).name.endswith(".pcd.bin") else KITTI_BIN_VALUES
