"""What the loader reads from a log's calibration besides the camera (:mod:`agplace.data.ground_plane`):
the LiDAR's axes in the vehicle frame (x forward, y left, z up; :mod:`agplace.common.vehicle_frame`)."""

from __future__ import annotations

from pathlib import Path

from agplace.common.kitti360_calibration import read_lidar_to_vehicle
from agplace.common.vehicle_frame import rotation_or_none

from .manifest import DatasetError


def lidar_axes(source_root: Path | str | None) -> tuple | None:
    """The LiDAR's axes in the vehicle frame (a [3, 3] rotation as nested tuples, for
    :class:`~agplace.data.transforms.PointTransform`'s ``to_vehicle``) from the KITTI-360 calibration of the
    source root; None when it has none (the sensor's axes are then taken as the vehicle's) or when the
    LiDAR is aligned with the vehicle to the file's precision (synthtown's)."""
    if not source_root:
        return None
    try:
        t = read_lidar_to_vehicle(source_root)
    except ValueError as e:
        raise DatasetError(str(e)) from None
    r = None if t is None else rotation_or_none(t)
    return None if r is None else tuple(map(tuple, r))
