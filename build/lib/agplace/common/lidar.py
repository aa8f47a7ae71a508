"""LiDAR scan files: the layouts agplace reads, by name.

The one definition of the layouts: :func:`agplace.data.io.load_points` reads every scan by it (training,
evaluation, the geometric baseline and ``datasets_tools verify`` all load scans through it), and
``datasets_tools.kitti360_format.read_velodyne`` checks KITTI-360 scans with it.

A manifest row names its scan's layout in the ``lidar_format`` column, written by the reader that found
the scan (it knows the sensor; a file's suffix does not: RobotCar's ``.bin`` files hold three different
layouts). The value is a layout name, optionally with a scale: ``submap_f64x3:scale=20`` (metres per
stored unit, multiplied into x, y and z; default 1). Every layout loads as [N, 4] float32
(x, y, z, intensity); a layout without intensity gets 0 there, a planar scan z = 0.

Layouts (:data:`LAYOUTS`):

- ``kitti_bin_f32x4``: KITTI-360 / synthtown ``velodyne_points/data/*.bin``, float32, point after point
  (x, y, z, reflectance);
- ``nuscenes_pcd_bin_f32x5``: nuScenes ``LIDAR_TOP/*.pcd.bin``, float32, point after point (x, y, z,
  intensity, ring index; the ring index is dropped);
- ``robotcar_velodyne_f32_4xN``: Oxford Radar RobotCar ``velodyne_left|velodyne_right/<t>.bin``, the SDK's
  binary point clouds (``velodyne.py``: float32 reshaped to (4, N)): channel after channel, i.e. all N x,
  then all y, then all z, then all intensities; in the sensor frame, not motion compensated;
- ``robotcar_lms_f64x3``: Oxford RobotCar ``lms_front|lms_rear/<t>.bin``, one SICK LMS-151 scan: float64,
  point after point (x, y, reflectance) in the scan plane (``build_pointcloud.py``); loaded with z = 0.
  One push-broom line, not a 3D cloud;
- ``robotcar_ldmrs_f64x3``: Oxford RobotCar ``ldmrs/<t>.bin``, one SICK LD-MRS scan: float64, point after
  point (x, y, z), no reflectance;
- ``submap_f64x3``: PointNetVLAD / MinkLoc++-style pre-built submaps (``<run>/pointcloud_20m*/<t>.bin``):
  float64, point after point (x, y, z), 4096 points, ground removed. PointNetVLAD's benchmark files are
  shifted to zero mean and rescaled into [-1, 1] per axis, so their metric scale is not in the file: the
  reader records the scale it is told (``submap_scale``).

Not loadable, named so that a manifest can say what it holds and the error says what to do:

- ``robotcar_velodyne_raw_png``: Radar RobotCar's raw Velodyne ``.png`` scans (ranges, intensities and
  azimuths packed into an 8-bit image; the SDK's ``load_velodyne_raw`` and
  ``velodyne_ranges_intensities_angles_to_pointcloud`` decode them).

A row without ``lidar_format`` (a manifest written before the column, or a reader that leaves it empty:
KITTI-360 / synthtown, nuScenes) keeps the rule by file name that agplace has always used:
``.pcd.bin`` is nuScenes' layout, every other name KITTI-360's (:func:`legacy_layout`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

KITTI_BIN_VALUES = 4
NUSCENES_PCD_BIN_VALUES = 5


@dataclass(frozen=True)
class LidarLayout:
    """How one kind of scan file stores its points.

    dtype: numpy dtype string (little-endian float32 ``<f4`` or float64 ``<f8``); values: numbers per point;
    channel_major: True when the file holds channel after channel (V x N), False for point after point
    (N x V); columns: what each value is, mapped onto (x, y, z, intensity) when loading ("" = not stored,
    loaded as 0); loadable: False for a layout agplace names but cannot decode (``hint`` says what to do).
    """

    name: str
    dtype: str
    values: int
    channel_major: bool
    columns: tuple[str, ...]
    what: str
    loadable: bool = True
    hint: str = ""

    @property
    def itemsize(self) -> int:
        return 8 if self.dtype.endswith("8") else 4

    @property
    def point_bytes(self) -> int:
        return self.itemsize * self.values


KITTI_BIN = "kitti_bin_f32x4"
NUSCENES_PCD_BIN = "nuscenes_pcd_bin_f32x5"
ROBOTCAR_VELODYNE = "robotcar_velodyne_f32_4xN"
ROBOTCAR_VELODYNE_RAW = "robotcar_velodyne_raw_png"
ROBOTCAR_LMS = "robotcar_lms_f64x3"
ROBOTCAR_LDMRS = "robotcar_ldmrs_f64x3"
SUBMAP = "submap_f64x3"

LAYOUTS: dict[str, LidarLayout] = {lay.name: lay for lay in (
    LidarLayout(KITTI_BIN, "<f4", KITTI_BIN_VALUES, False, ("x", "y", "z", "intensity"),
                "float32 N x 4 (x, y, z, reflectance), KITTI-360 / synthtown"),
    LidarLayout(NUSCENES_PCD_BIN, "<f4", NUSCENES_PCD_BIN_VALUES, False, ("x", "y", "z", "intensity", "ring"),
                "float32 N x 5 (x, y, z, intensity, ring index), nuScenes"),
    LidarLayout(ROBOTCAR_VELODYNE, "<f4", 4, True, ("x", "y", "z", "intensity"),
                "float32 4 x N (all x, then all y, all z, all intensities), Radar RobotCar Velodyne binary"),
    LidarLayout(ROBOTCAR_LMS, "<f8", 3, False, ("x", "y", "intensity"),
                "float64 N x 3 (x, y, reflectance) in the scan plane, RobotCar SICK LMS-151"),
    LidarLayout(ROBOTCAR_LDMRS, "<f8", 3, False, ("x", "y", "z"),
                "float64 N x 3 (x, y, z), RobotCar SICK LD-MRS"),
    LidarLayout(SUBMAP, "<f8", 3, False, ("x", "y", "z"),
                "float64 N x 3 (x, y, z), a PointNetVLAD / MinkLoc++-style pre-built submap"),
    LidarLayout(ROBOTCAR_VELODYNE_RAW, "", 0, False, (), "Radar RobotCar raw Velodyne scan (packed 8-bit PNG)",
                loadable=False,
                hint="agplace reads the binary form: convert the raw scans with the RobotCar SDK's velodyne.py "
                     "(load_velodyne_raw, then velodyne_ranges_intensities_angles_to_pointcloud) and save each "
                     "4 x N float32 array as <timestamp>.bin (array.astype('float32').tofile(path)) in a folder "
                     "of its own, then read that folder"),
)}


@dataclass(frozen=True)
class LidarFormat:
    """A manifest's ``lidar_format`` value parsed: the layout and the metres per stored unit."""

    layout: LidarLayout
    scale: float = 1.0

    @property
    def name(self) -> str:
        return self.layout.name

    def __str__(self) -> str:
        return format_spec(self.layout.name, self.scale)


def format_spec(name: str, scale: float = 1.0) -> str:
    """The ``lidar_format`` text of a layout and scale: ``name``, or ``name:scale=S`` when S != 1."""
    if name not in LAYOUTS:
        raise ValueError(f"unknown LiDAR layout {name!r}; known: {', '.join(LAYOUTS)}")
    _check_scale(scale, name)
    return name if scale == 1.0 else f"{name}:scale={float(scale)!r}"


def _check_scale(scale: float, what: str) -> None:
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"{what}: scale must be a positive number of metres per stored unit, got {scale!r}")


def parse_format(text: str) -> LidarFormat:
    """A ``lidar_format`` value (``name`` or ``name:scale=S``) -> :class:`LidarFormat`; ValueError for an
    unknown name or a bad scale (the message lists the known names)."""
    name, _, params = text.strip().partition(":")
    if name not in LAYOUTS:
        raise ValueError(f"unknown LiDAR layout {name!r} (lidar_format {text!r}); known: {', '.join(LAYOUTS)}")
    scale = 1.0
    if params:
        key, eq, value = params.partition("=")
        if key.strip() != "scale" or not eq:
            raise ValueError(f"lidar_format {text!r}: the only parameter is scale=<metres per unit>")
        try:
            scale = float(value)
        except ValueError:
            raise ValueError(f"lidar_format {text!r}: scale {value!r} is not a number") from None
        _check_scale(scale, f"lidar_format {text!r}")
    return LidarFormat(LAYOUTS[name], scale)


def legacy_layout(path: Path | str) -> LidarLayout:
    """The layout of a scan whose manifest row names none: by the file's name, as before the
    ``lidar_format`` column (``.pcd.bin`` nuScenes, everything else KITTI-360)."""
    return LAYOUTS[NUSCENES_PCD_BIN if Path(path).name.endswith(".pcd.bin") else KITTI_BIN]


def values_per_point(path: Path | str) -> int:
    """Float32 values per point of a scan without a recorded layout (:func:`legacy_layout`)."""
    return legacy_layout(path).values
