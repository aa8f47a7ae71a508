"""Loading raw samples with clear errors: camera images, LiDAR clouds, aerial tiles.

Every error names the file and the problem (missing, corrupt PNG, wrong LiDAR layout, empty or all-NaN
cloud), so a bad file in a large dataset is found at once.

How a file is stored is what its manifest row says (``image_format``, ``lidar_format``:
:mod:`agplace.common.camera`, :mod:`agplace.common.lidar`), never guessed from its suffix; a row that says
nothing keeps the behaviour of manifests written before those columns.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from agplace.common.camera import BAYER_PATTERNS, bayer_pattern
from agplace.common.lidar import (
    KITTI_BIN,
    LAYOUTS,
    NUSCENES_PCD_BIN,
    ROBOTCAR_LDMRS,
    ROBOTCAR_LMS,
    ROBOTCAR_VELODYNE,
    SUBMAP,
    LidarFormat,
    LidarLayout,
    legacy_layout,
    parse_format,
)


class SampleError(ValueError):
    """A raw file that cannot be used; the message names the file."""


def decode_image(data: bytes) -> np.ndarray | None:
    """RGB uint8 [H, W, 3] of PNG/JPEG bytes, or None when empty, truncated or undecodable."""
    if not data:
        return None  # cv2.imdecode raises on an empty buffer
    if data.startswith(b"\x89PNG") and not data.rstrip(b"\0").endswith(b"IEND\xaeB`\x82"):
        return None
    if data.startswith(b"\xff\xd8") and not data.rstrip(b"\0").endswith(b"\xff\xd9"):
        return None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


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


# ---------------------------------------------------------------------------------------------- camera

# OpenCV names its Bayer conversions after the colours of the second and third pixels of the mosaic's
# second row, not after the sensor's top-left 2 x 2 cell: a sensor cell G B / R G ("gbrg") has R G on the
# second row, so it is OpenCV's "GR" (alias COLOR_BayerGBRG2RGB since OpenCV 4.x; the two-letter names work
# in every release). tests/test_camera_formats.py mosaics known colours by hand and checks each entry.
_BAYER_TO_RGB = {"rggb": cv2.COLOR_BayerBG2RGB, "bggr": cv2.COLOR_BayerRG2RGB,
                 "grbg": cv2.COLOR_BayerGB2RGB, "gbrg": cv2.COLOR_BayerGR2RGB}
assert set(_BAYER_TO_RGB) == set(BAYER_PATTERNS)


def demosaic(raw: np.ndarray, pattern: str) -> np.ndarray:
    """A single-channel Bayer mosaic [H, W] (uint8 or uint16) -> [H, W, 3] uint8 RGB (OpenCV's bilinear
    demosaicing; 16-bit values are scaled to 8 bits). ``pattern``: the sensor's top-left 2 x 2 cell, row
    by row (``gbrg``: G B / R G), as the RobotCar SDK names it."""
    if pattern not in _BAYER_TO_RGB:
        raise ValueError(f"unknown Bayer pattern {pattern!r}; one of {', '.join(BAYER_PATTERNS)}")
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"a Bayer mosaic is one 8- or 16-bit channel, got shape {raw.shape} {raw.dtype}")
    rgb = cv2.cvtColor(np.ascontiguousarray(raw), _BAYER_TO_RGB[pattern])
    if rgb.dtype == np.uint16:
        rgb = np.round(rgb / 257.0).astype(np.uint8)
    return rgb


def load_rgb(path: Path, image_format: str = "") -> np.ndarray:
    """[H, W, 3] uint8 RGB. ``image_format`` (:mod:`agplace.common.camera`): ``""`` decodes the file as
    stored; ``bayer_<pattern>`` reads one raw channel and demosaics it (:func:`demosaic`)."""
    path = Path(path)
    if not path.is_file():
        raise SampleError(f"{path}: image missing")
    try:
        pattern = bayer_pattern(image_format)
    except ValueError as e:
        raise SampleError(f"{path}: {e}") from None
    if pattern is None:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise SampleError(f"{path}: not a decodable image (corrupt or truncated)")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise SampleError(f"{path}: not a decodable image (corrupt or truncated)")
    if raw.ndim != 2:
        raise SampleError(f"{path}: has {raw.shape[2]} channels, but its manifest row says {image_format} (a raw "
                          "Bayer mosaic has one): images demosaiced already are read with an empty image_format "
                          "(RobotCar reader: demosaic='none')")
    try:
        return demosaic(raw, pattern)
    except ValueError as e:
        raise SampleError(f"{path}: {e}") from None


# ---------------------------------------------------------------------------------------------- LiDAR

def _read_values(path: Path, layout: LidarLayout) -> np.ndarray:
    """The file's numbers as [N, values] float64 in point order (channel-major files transposed); the size
    is checked on bytes (np.fromfile silently drops a trailing partial value)."""
    if not path.is_file():
        raise SampleError(f"{path}: LiDAR file missing")
    n_bytes = path.stat().st_size
    if n_bytes == 0:
        raise SampleError(f"{path}: empty point cloud")
    if n_bytes % layout.point_bytes:
        kind = "float32" if layout.itemsize == 4 else "float64"
        raise SampleError(f"{path}: {n_bytes} bytes is not a whole number of {layout.point_bytes}-byte points "
                          f"({layout.values} {kind} each, {layout.name}): truncated or not a LiDAR scan of "
                          "that layout")
    raw = np.fromfile(path, dtype=np.dtype(layout.dtype))
    values = raw.reshape(layout.values, -1).T if layout.channel_major else raw.reshape(-1, layout.values)
    return values


_XYZI = ("x", "y", "z", "intensity")


def _xyzi(path: Path, layout: LidarLayout, values: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """[N, values] in the layout's columns -> [N, 4] float32 (x, y, z, intensity; 0 where not stored),
    coordinates times ``scale``, non-finite points dropped (an error when none is left)."""
    if layout.columns == _XYZI and values.flags.c_contiguous:
        out = values.copy() if scale != 1.0 else values  # already the output's columns (KITTI .bin)
    else:
        out = np.zeros((len(values), 4), values.dtype)  # float32 files stay float32 (no copy through float64)
        for j, col in enumerate(_XYZI):
            if col in layout.columns:
                out[:, j] = values[:, layout.columns.index(col)]
    if scale != 1.0:
        out[:, :3] *= scale
    # a point is kept when its 4 values are finite: the [N, 4] bools read as one uint32 per point (all four
    # bytes 1), which numpy compares far faster than it reduces .all(axis=1)
    finite = np.isfinite(out).view(np.uint32)[:, 0] == 0x01010101
    if not finite.all():
        out = out[finite]
    if len(out) == 0:
        raise SampleError(f"{path}: no finite point (all NaN/inf)")
    return np.ascontiguousarray(out, dtype=np.float32)


def load_kitti_bin(path: Path, scale: float = 1.0) -> np.ndarray:
    """KITTI-360 / synthtown ``.bin``: float32 N x 4 (x, y, z, reflectance) -> [N, 4] float32."""
    lay = LAYOUTS[KITTI_BIN]
    return _xyzi(path, lay, _read_values(path, lay), scale)


def load_nuscenes_pcd_bin(path: Path, scale: float = 1.0) -> np.ndarray:
    """nuScenes ``.pcd.bin``: float32 N x 5 (x, y, z, intensity, ring) -> [N, 4] (the ring dropped)."""
    lay = LAYOUTS[NUSCENES_PCD_BIN]
    return _xyzi(path, lay, _read_values(path, lay), scale)


def load_robotcar_velodyne(path: Path, scale: float = 1.0) -> np.ndarray:
    """Radar RobotCar Velodyne binary ``<t>.bin``: float32 stored 4 x N (all x, all y, all z, all
    intensities: the SDK's ``np.fromfile(path, np.float32).reshape((4, -1))``) -> [N, 4]. The points are in
    the sensor frame as the SDK gives them (no extrinsics applied, not motion compensated)."""
    lay = LAYOUTS[ROBOTCAR_VELODYNE]
    return _xyzi(path, lay, _read_values(path, lay), scale)


def load_robotcar_lms(path: Path, scale: float = 1.0) -> np.ndarray:
    """RobotCar SICK LMS-151 ``<t>.bin``: float64 N x 3 (x, y, reflectance) in the scan plane -> [N, 4]
    with z = 0 (one push-broom line: the SDK builds 3D clouds from many such scans and the INS poses)."""
    lay = LAYOUTS[ROBOTCAR_LMS]
    return _xyzi(path, lay, _read_values(path, lay), scale)


def load_robotcar_ldmrs(path: Path, scale: float = 1.0) -> np.ndarray:
    """RobotCar SICK LD-MRS ``<t>.bin``: float64 N x 3 (x, y, z) -> [N, 4] with intensity 0."""
    lay = LAYOUTS[ROBOTCAR_LDMRS]
    return _xyzi(path, lay, _read_values(path, lay), scale)


def load_submap(path: Path, scale: float = 1.0) -> np.ndarray:
    """A PointNetVLAD / MinkLoc++-style submap ``<t>.bin``: float64 N x 3 (x, y, z; 4096 points in the
    benchmark, normalised to [-1, 1]) -> [N, 4] with coordinates times ``scale`` (metres per stored unit)
    and intensity 0."""
    lay = LAYOUTS[SUBMAP]
    return _xyzi(path, lay, _read_values(path, lay), scale)


_LOADERS = {KITTI_BIN: load_kitti_bin, NUSCENES_PCD_BIN: load_nuscenes_pcd_bin,
            ROBOTCAR_VELODYNE: load_robotcar_velodyne, ROBOTCAR_LMS: load_robotcar_lms,
            ROBOTCAR_LDMRS: load_robotcar_ldmrs, SUBMAP: load_submap}
"""One loader per loadable layout, each ``(path, scale) -> [N, 4]`` float32 (coordinates times ``scale``)."""


def load_points(path: Path, lidar_format: str | LidarFormat | None = None) -> np.ndarray:
    """A LiDAR scan -> [N, 4] float32 (x, y, z, intensity) in the sensor frame.

    ``lidar_format``: the manifest row's ``lidar_format`` (:mod:`agplace.common.lidar`; e.g.
    ``robotcar_velodyne_f32_4xN``, ``submap_f64x3:scale=20``), each layout read by its own loader. Empty or
    None: the layout from the file's name, as before the column (KITTI-360 / synthtown ``.bin`` float32 x 4;
    nuScenes ``.pcd.bin`` float32 x 5). A file that is not a whole number of points is an error (a truncated
    scan), so is one with no finite point; other non-finite points are dropped.
    """
    path = Path(path)
    if isinstance(lidar_format, LidarFormat):
        fmt = lidar_format
    elif lidar_format:
        try:
            fmt = parse_format(lidar_format)
        except ValueError as e:
            raise SampleError(f"{path}: {e}") from None
    else:
        fmt = LidarFormat(legacy_layout(path))
    if not fmt.layout.loadable:
        raise SampleError(f"{path}: a {fmt.layout.what} ({fmt.name}), which agplace does not decode; "
                          f"{fmt.layout.hint}")
    return _LOADERS[fmt.name](path, fmt.scale)
