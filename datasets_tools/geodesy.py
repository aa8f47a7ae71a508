"""Geodesy shared by the dataset tools: KITTI-360's scaled Mercator world frame and OXTS poses.

KITTI-360 (kitti360scripts ``convertOxtsToPose`` / ``convertPoseToOxts``) places its world frame at a
lake in Karlsruhe and uses a *scaled* spherical Mercator: ``mx = s * R * lon``,
``my = s * R * ln(tan(pi/4 + lat/2))`` with ``R = 6378137`` m and ``s = cos(origin latitude)`` fixed
for the whole dataset. The world coordinates are these values minus the origin's. Since EPSG:3857 uses
the same sphere, the world frame is exactly ``s * (EPSG:3857 - EPSG:3857(origin))``: web-map tiles are
axis-aligned squares in it, which is what synthtown and the tile tools rely on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS_M = 6378137.0
WGS84_E2 = 6.69437999014e-3  # the WGS-84 ellipsoid's first eccentricity squared
KITTI360_ORIGIN_LAT = 48.9843445
KITTI360_ORIGIN_LON = 8.4295857


def lat_to_scale(lat: float) -> float:
    """Mercator scale factor of a latitude in degrees (KITTI's ``latToScale``)."""
    return math.cos(math.radians(lat))


def latlon_to_mercator(lat, lon, scale: float):
    """Degrees -> scaled Mercator metres (x east, y north); numpy arrays or floats."""
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    mx = scale * np.radians(lon) * EARTH_RADIUS_M
    my = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    return mx, my


def mercator_to_latlon(mx, my, scale: float):
    """Inverse of :func:`latlon_to_mercator`: scaled Mercator metres -> (lat, lon) degrees."""
    mx = np.asarray(mx, dtype=np.float64)
    my = np.asarray(my, dtype=np.float64)
    lon = np.degrees(mx / (scale * EARTH_RADIUS_M))
    lat = 2.0 * np.degrees(np.arctan(np.exp(my / (scale * EARTH_RADIUS_M)))) - 90.0
    return lat, lon


@dataclass(frozen=True)
class MercatorFrame:
    """A scaled-Mercator world frame: origin (lat, lon) and the fixed scale of the origin latitude.

    ``KITTI360_FRAME`` is the frame of KITTI-360's ``poses.txt``; synthtown writes its poses in it.
    """

    origin_lat: float = KITTI360_ORIGIN_LAT
    origin_lon: float = KITTI360_ORIGIN_LON

    @property
    def scale(self) -> float:
        return lat_to_scale(self.origin_lat)

    @property
    def origin_xy(self) -> tuple[float, float]:
        ox, oy = latlon_to_mercator(self.origin_lat, self.origin_lon, self.scale)
        return float(ox), float(oy)

    def to_xy(self, lat, lon):
        """(lat, lon) degrees -> world (x east, y north) in frame units."""
        mx, my = latlon_to_mercator(lat, lon, self.scale)
        ox, oy = self.origin_xy
        return mx - ox, my - oy

    def to_latlon(self, x, y):
        """World (x, y) -> (lat, lon) degrees."""
        ox, oy = self.origin_xy
        return mercator_to_latlon(np.asarray(x) + ox, np.asarray(y) + oy, self.scale)

    def from_web_mercator(self, wx, wy):
        """EPSG:3857 metres -> world frame (a uniform scale and a shift)."""
        s = self.scale
        ox, oy = self.origin_xy
        return s * np.asarray(wx, dtype=np.float64) - ox, s * np.asarray(wy, dtype=np.float64) - oy

    def to_web_mercator(self, x, y):
        """World frame -> EPSG:3857 metres."""
        s = self.scale
        ox, oy = self.origin_xy
        return (np.asarray(x, dtype=np.float64) + ox) / s, (np.asarray(y, dtype=np.float64) + oy) / s

    def metres_per_unit(self, lat: float) -> float:
        """True ground metres per world unit at a latitude (1 at the origin latitude)."""
        return lat_to_scale(lat) / self.scale


KITTI360_FRAME = MercatorFrame()


def metres_per_radian(lat_deg):
    """(metres per radian of longitude along the parallel, metres per radian of latitude) at ``lat_deg``
    on the WGS-84 ellipsoid: a local tangent plane's east and north scales, exact to well under a
    millimetre for offsets of metres."""
    s = np.sin(np.radians(lat_deg))
    w = np.sqrt(1.0 - WGS84_E2 * s * s)
    return EARTH_RADIUS_M / w * np.cos(np.radians(lat_deg)), EARTH_RADIUS_M * (1.0 - WGS84_E2) / w ** 3


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """OXTS rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (body -> world), as in KITTI's devkit. [3, 3]"""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rpy_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_rpy` (KITTI-360 ``convertPoseToOxts``): (roll, pitch, yaw) radians."""
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = math.atan2(-r[2, 0], math.hypot(r[2, 1], r[2, 2]))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


def oxts_to_pose(lat: float, lon: float, alt: float, roll: float, pitch: float, yaw: float,
                 frame: MercatorFrame = KITTI360_FRAME) -> np.ndarray:
    """One OXTS packet -> 4x4 IMU-to-world pose in ``frame`` (z = altitude, as KITTI-360 does)."""
    x, y = frame.to_xy(lat, lon)
    pose = np.eye(4)
    pose[:3, :3] = rotation_rpy(roll, pitch, yaw)
    pose[:3, 3] = [float(x), float(y), alt]
    return pose


def poses_to_positions(poses: np.ndarray, frame: MercatorFrame = KITTI360_FRAME) -> tuple[list[float], ...]:
    """[N, 4, 4] (or [N, 3, 4]) poses -> (lat, lon, alt, yaw) lists: :func:`pose_to_oxts`'s values for
    each pose (lat/lon by the same numpy formulas on arrays, yaw by the same ``math.atan2``)."""
    poses = np.asarray(poses, dtype=np.float64)
    lat, lon = frame.to_latlon(poses[:, 0, 3], poses[:, 1, 3])
    yaw = [math.atan2(a, b) for a, b in zip(poses[:, 1, 0].tolist(), poses[:, 0, 0].tolist())]
    return np.asarray(lat).tolist(), np.asarray(lon).tolist(), poses[:, 2, 3].tolist(), yaw


def pose_to_oxts(pose: np.ndarray, frame: MercatorFrame = KITTI360_FRAME) -> tuple[float, ...]:
    """4x4 (or 3x4) IMU-to-world pose -> (lat, lon, alt, roll, pitch, yaw)."""
    lat, lon = frame.to_latlon(pose[0, 3], pose[1, 3])
    roll, pitch, yaw = rpy_from_rotation(np.asarray(pose)[:3, :3])
    return float(lat), float(lon), float(pose[2, 3]), roll, pitch, yaw
