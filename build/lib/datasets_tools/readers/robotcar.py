"""Oxford RobotCar and Oxford Radar RobotCar traversals -> the frames table.

Layout per traversal ``<root>/<traversal>/`` (e.g. ``2014-12-09-13-21-02``):

- ``gps/ins.csv``: the NovAtel INS at 50 Hz: timestamp in microseconds, ins_status, latitude, longitude,
  altitude, northing, easting, down, utm_zone, velocity_north/east/down, roll, pitch, yaw. The angles are
  radians in the NED frame: yaw 0 = facing north, positive clockwise seen from above. The manifest's yaw
  is ENU (0 = facing east, positive counter-clockwise), so ``yaw_enu = pi/2 - yaw_ned``, wrapped to
  [-pi, pi) as every reader's (north 0 -> pi/2, east pi/2 -> 0, south pi -> -pi/2, west -pi/2 -> -pi).
- camera images ``<camera>/<timestamp>.png``: the raw images are single-channel Bayer mosaics, demosaiced
  when loaded (``image_format`` ``bayer_gbrg`` for the Bumblebee stereo cameras ``stereo/left|centre|right``,
  ``bayer_rggb`` for the Grasshopper ``mono_left|right|rear``: the patterns of the SDK's ``image.py``);
- LiDAR scans ``<lidar>/<timestamp>.bin``, each layout read by its own loader (:mod:`agplace.common.lidar`),
  which this reader records per frame (``lidar_format``) from the sensor folder, never from the suffix:
  ``lms_front|lms_rear`` SICK LMS-151 (float64 N x 3: x, y, reflectance, one planar push-broom line),
  ``ldmrs`` SICK LD-MRS (float64 N x 3: x, y, z), and from the Radar RobotCar ``velodyne_left|right``
  HDL-32E binaries (float32 stored 4 x N: all x, then all y, all z, all intensities; the SDK's
  ``velodyne.py``). Radar RobotCar's raw Velodyne ``.png`` scans (ranges and azimuths packed into 8-bit
  pixels) are not decoded: a folder holding only those is an error that says how to convert them.
  Pre-built PointNetVLAD / MinkLoc++ submaps (``pointcloud_20m`` / ``pointcloud_20m_10overlap``: float64
  N x 3, 4096 points, normalised to [-1, 1]) are read from a folder inside the traversal (link the
  benchmark's ``oxford/<run>/pointcloud_20m`` there) with ``lidar_format='submap_f64x3'`` and the scale
  they were normalised by (``submap_scale``, metres per unit), usually with ``anchor='lidar'``.

Frames are the camera images (``anchor='camera'``) or the LiDAR scans (``anchor='lidar'``: a submap every
~10 m, each taking the nearest image); each takes the nearest INS row and the nearest scan (or image) in
time.

Assumptions, not checked against calibration or real files here: scans are left in their sensor frame
(the SDK's extrinsics are not applied), and ``data.north_up`` rotates them by the INS heading as if x
pointed forward and z up (the SDK's Velodyne conversion gives z up; the forward axis of each sensor is its
extrinsics'); PointNetVLAD's submaps were, to our understanding, assembled from many scans in the world
frame before being centred and rescaled, so their axes need not be the vehicle's and a heading rotation
may be wrong for them. ``datasets_tools verify --alignment`` shows whether a choice lines scans up with
the map.
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import numpy as np

from agplace.common.camera import BAYER_PATTERNS, bayer_format
from agplace.common.lidar import (
    LAYOUTS,
    ROBOTCAR_LDMRS,
    ROBOTCAR_LMS,
    ROBOTCAR_VELODYNE,
    ROBOTCAR_VELODYNE_RAW,
    SUBMAP,
    format_spec,
)

from ..frames import ReadResult, SkippedFrame
from ._common import RawFrame, finish, pick_sequences

log = logging.getLogger(__name__)

INS_COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "yaw")
GOOD_STATUS = "INS_SOLUTION_GOOD"

BAYER_STEREO = "gbrg"  # the SDK's image.py: Bumblebee XB3 / Bumblebee2 stereo cameras
BAYER_MONO = "rggb"  # Grasshopper2 mono cameras
DEMOSAIC_CHOICES = ("auto", "none", *BAYER_PATTERNS)

SENSOR_LAYOUTS = {"lms_front": ROBOTCAR_LMS, "lms_rear": ROBOTCAR_LMS, "ldmrs": ROBOTCAR_LDMRS,
                  "velodyne_left": ROBOTCAR_VELODYNE, "velodyne_right": ROBOTCAR_VELODYNE}
"""The layout of each RobotCar LiDAR folder (``lidar_format='auto'``)."""
READABLE_LAYOUTS = (ROBOTCAR_LMS, ROBOTCAR_LDMRS, ROBOTCAR_VELODYNE, SUBMAP)
ANCHORS = ("camera", "lidar")


def yaw_ned_to_enu(yaw_ned):
    """INS yaw (NED: 0 = north, clockwise) -> ENU yaw (0 = east, counter-clockwise), unwrapped
    (``finish`` wraps it to [-pi, pi)); floats or arrays."""
    return math.pi / 2 - yaw_ned


def read_ins(path: Path) -> dict[str, np.ndarray]:
    """``gps/ins.csv`` -> arrays sorted by time: ``t_us`` int64, ``lat``/``lon`` degrees, ``alt`` metres,
    ``yaw`` NED radians (float64; empty or non-numeric -> NaN), ``status`` str."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; a RobotCar traversal needs its gps/ins.csv")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in INS_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a RobotCar ins.csv, missing columns {', '.join(missing)}")
        t, status, vals = [], [], {c: [] for c in ("latitude", "longitude", "altitude", "yaw")}
        for line, row in enumerate(reader, start=2):
            try:
                t.append(int(row["timestamp"]))
            except (TypeError, ValueError) as e:
                raise ValueError(f"{path} line {line}: bad timestamp {row['timestamp']!r}") from e
            status.append(row["ins_status"])
            for c, out in vals.items():
                out.append(_float(row[c]))
    order = np.argsort(np.asarray(t, dtype=np.int64), kind="stable")
    return {"t_us": np.asarray(t, dtype=np.int64)[order], "status": np.asarray(status, dtype=object)[order],
            "lat": np.asarray(vals["latitude"])[order], "lon": np.asarray(vals["longitude"])[order],
            "alt": np.asarray(vals["altitude"])[order], "yaw": np.asarray(vals["yaw"])[order]}


def _float(text: str | None) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def sensor_files(folder: Path, exts: tuple[str, ...]) -> tuple[np.ndarray, list[str]]:
    """(sorted timestamps in microseconds, file names) of ``<timestamp><ext>`` files in ``folder``;
    other names are ignored; where two extensions share a timestamp the first of ``exts`` wins."""
    best: dict[int, tuple[int, str]] = {}
    for p in folder.iterdir():
        if p.suffix in exts and p.stem.isdigit() and p.is_file():
            rank = exts.index(p.suffix)
            if int(p.stem) not in best or rank < best[int(p.stem)][0]:
                best[int(p.stem)] = (rank, p.name)
    stamps = sorted(best)
    return np.asarray(stamps, dtype=np.int64), [best[s][1] for s in stamps]


def nearest(sorted_t: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest value of ``sorted_t`` for each query and the gap |dt| (same units)."""
    if len(sorted_t) == 0:
        return np.zeros(len(query), dtype=np.int64), np.full(len(query), np.inf)
    hi = np.clip(np.searchsorted(sorted_t, query), 1, len(sorted_t) - 1) if len(sorted_t) > 1 else \
        np.zeros(len(query), dtype=np.int64)
    lo = np.maximum(hi - 1, 0)
    pick = np.where(np.abs(query - sorted_t[lo]) <= np.abs(sorted_t[hi] - query), lo, hi)
    return pick, np.abs(sorted_t[pick] - query).astype(np.float64)


def available_sequences(root: Path, camera: str) -> list[str]:
    """Traversal folders: those with a ``gps/ins.csv`` or a ``<camera>`` folder."""
    if not Path(root).is_dir():
        raise FileNotFoundError(f"{root}: RobotCar root is not a folder")
    return sorted(p.name for p in Path(root).iterdir()
                  if p.is_dir() and ((p / "gps" / "ins.csv").is_file() or (p / camera).is_dir()))


def camera_image_format(camera: str, demosaic: str) -> str:
    """The ``image_format`` of the ``camera`` folder's images: ``demosaic='auto'`` follows the SDK
    (``stereo/...`` gbrg, ``mono_...`` rggb; another folder must say), ``'none'`` reads them as stored
    (images demosaiced already), a pattern names it."""
    if demosaic not in DEMOSAIC_CHOICES:
        raise ValueError(f"demosaic={demosaic!r}: one of {', '.join(DEMOSAIC_CHOICES)}")
    if demosaic == "none":
        return ""
    if demosaic != "auto":
        return bayer_format(demosaic)
    head = Path(camera).parts[0] if camera else ""
    if head == "stereo":
        return bayer_format(BAYER_STEREO)
    if head in ("mono_left", "mono_right", "mono_rear"):
        return bayer_format(BAYER_MONO)
    raise ValueError(f"camera={camera!r}: not a RobotCar camera folder (stereo/..., mono_left|right|rear), so its "
                     f"Bayer pattern is unknown: pass demosaic= one of {', '.join(BAYER_PATTERNS)}, or 'none' for "
                     "images that are RGB already")


def lidar_layout(lidar: str, lidar_format: str, submap_scale: float | None) -> str:
    """The ``lidar_format`` recorded for the ``lidar`` folder's scans: ``'auto'`` from the sensor folder
    (:data:`SENSOR_LAYOUTS`), else the layout named; ``submap_f64x3`` needs ``submap_scale``."""
    if lidar_format == "auto":
        name = Path(lidar).name
        if name not in SENSOR_LAYOUTS:
            raise ValueError(f"lidar={lidar!r}: not a RobotCar sensor folder ({', '.join(SENSOR_LAYOUTS)}), so the "
                             f"layout of its scans is unknown: pass lidar_format= one of {', '.join(READABLE_LAYOUTS)}"
                             f" (pre-built PointNetVLAD / MinkLoc++ submaps: {SUBMAP} with submap_scale=...)")
        layout = SENSOR_LAYOUTS[name]
    elif lidar_format in READABLE_LAYOUTS:
        layout = lidar_format
    else:
        known = ", ".join(("auto", *READABLE_LAYOUTS))
        why = " (not decoded: convert the raw scans to .bin first)" if lidar_format == ROBOTCAR_VELODYNE_RAW else ""
        raise ValueError(f"lidar_format={lidar_format!r}{why}: one of {known}")
    if layout == SUBMAP:
        if submap_scale is None:
            raise ValueError(f"lidar_format={SUBMAP}: pass submap_scale=<metres per stored unit>. PointNetVLAD's "
                             "submaps are normalised into [-1, 1] per axis, so their metric scale is not in the "
                             "files; submap_scale=1 keeps the normalised units (then set model.voxel_size and "
                             "data.max_range in those units)")
        return format_spec(SUBMAP, float(submap_scale))
    if submap_scale is not None:
        raise ValueError(f"submap_scale is for lidar_format={SUBMAP}, not {layout}")
    return layout


def _scan_files(lidar_dir: Path, layout: str) -> tuple[np.ndarray, list[str]]:
    """The ``.bin`` scans of a LiDAR folder; a Velodyne folder holding only raw ``.png`` scans is an error
    saying how to convert them."""
    t, files = sensor_files(lidar_dir, (".bin",))
    if len(t) == 0 and layout == ROBOTCAR_VELODYNE:
        raw_t, _ = sensor_files(lidar_dir, (".png",))
        if len(raw_t):
            raise ValueError(f"{lidar_dir}: {len(raw_t)} raw Velodyne scans (<timestamp>.png) and no binary ones "
                             f"(<timestamp>.bin); {LAYOUTS[ROBOTCAR_VELODYNE_RAW].hint}")
    return t, files


def read(root: Path, sequences: list[str] | None = None, *, camera: str = "stereo/centre",
         lidar: str = "lms_front", every: int = 1, tolerance_s: float = 0.1,
         good_ins_only: bool = False, demosaic: str = "auto", lidar_format: str = "auto",
         submap_scale: float | None = None, anchor: str = "camera") -> ReadResult:
    """Read RobotCar traversals.

    Frames are every ``every``-th camera image (``anchor='camera'``) or LiDAR scan (``anchor='lidar'``);
    frame = its index among all of the traversal's images (scans), so numbers do not depend on ``every``;
    timestamp = that sensor's time in seconds. The nearest INS row and the nearest scan (image) must lie
    within ``tolerance_s`` seconds, else the frame is skipped with the gap. ``lidar=""`` or a traversal
    without that folder gives ``lidar = ""`` (``anchor='lidar'`` needs the folder). yaw is converted NED ->
    ENU (``pi/2 - yaw``, wrapped to [-pi, pi)). INS rows whose ins_status is not INS_SOLUTION_GOOD are used
    (a warning counts the frames that took one) unless ``good_ins_only``, which drops them before the
    association.

    demosaic: ``auto`` (the SDK's Bayer pattern of the camera: stereo gbrg, mono rggb), ``none`` (the images
    are RGB already, e.g. demosaiced copies) or a pattern (rggb, bggr, grbg, gbrg): recorded per frame as
    ``image_format``. lidar_format: ``auto`` (the layout of the RobotCar sensor folder ``lidar``) or one of
    robotcar_lms_f64x3, robotcar_ldmrs_f64x3, robotcar_velodyne_f32_4xN, submap_f64x3 (with
    ``submap_scale``, metres per stored unit): recorded per frame as ``lidar_format``.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if anchor not in ANCHORS:
        raise ValueError(f"anchor={anchor!r}: one of {', '.join(ANCHORS)}")
    if anchor == "lidar" and not lidar:
        raise ValueError("anchor='lidar' makes frames of the LiDAR scans: name the folder (lidar=...)")
    image_format = camera_image_format(camera, demosaic)
    scan_format = lidar_layout(lidar, lidar_format, submap_scale) if lidar else ""
    root = Path(root)
    seqs = pick_sequences(available_sequences(root, camera), sequences, root, "RobotCar traversal")
    tol_us = tolerance_s * 1e6
    raws: list[RawFrame] = []
    skipped: list[SkippedFrame] = []
    for seq in seqs:
        ins = read_ins(root / seq / "gps" / "ins.csv")
        if good_ins_only:
            keep = ins["status"] == GOOD_STATUS
            ins = {k: v[keep] for k, v in ins.items()}
        cam_dir = root / seq / camera
        if not cam_dir.is_dir():
            raise FileNotFoundError(f"{cam_dir}: camera folder missing")
        cam_t, cam_files = sensor_files(cam_dir, (".png",))
        lidar_dir = root / seq / lidar if lidar else None
        has_lidar = lidar_dir is not None and lidar_dir.is_dir()
        lid_t, lid_files = _scan_files(lidar_dir, scan_format.partition(":")[0]) if has_lidar else (None, None)
        if anchor == "lidar":
            if not has_lidar:
                raise FileNotFoundError(f"{lidar_dir}: LiDAR folder missing (anchor='lidar' makes frames of its scans)")
            anchor_t, other_t, other_what = lid_t, cam_t, f"{camera} image"
        else:
            anchor_t, other_t, other_what = cam_t, lid_t, f"{lidar} scan"
        frames = np.arange(0, len(anchor_t), every)
        t_frames = anchor_t[frames]
        ins_i, ins_dt = nearest(ins["t_us"], t_frames)
        has_other = anchor == "lidar" or has_lidar
        if has_other:
            oth_i, oth_dt = nearest(other_t, t_frames)
        what = "camera" if anchor == "camera" else f"{lidar} scan"
        not_good = 0
        for k, frame in enumerate(frames.tolist()):
            reason = None
            if ins_dt[k] > tol_us:
                row = "INS_SOLUTION_GOOD INS row" if good_ins_only else "INS row"
                reason = (f"no {row} within {tolerance_s} s of {what} {t_frames[k]} "
                          f"(nearest {ins_dt[k] / 1e6:.3f} s)")
            elif has_other and oth_dt[k] > tol_us:
                reason = (f"no {other_what} within {tolerance_s} s of {what} {t_frames[k]} "
                          f"(nearest {oth_dt[k] / 1e6:.3f} s)")
            if reason:
                skipped.append(SkippedFrame(seq, frame, reason))
                continue
            j = ins_i[k]
            not_good += ins["status"][j] != GOOD_STATUS
            if anchor == "lidar":
                image_rel = f"{seq}/{camera}/{cam_files[oth_i[k]]}"
                lidar_rel = f"{seq}/{lidar}/{lid_files[frame]}"
            else:
                image_rel = f"{seq}/{camera}/{cam_files[frame]}"
                lidar_rel = f"{seq}/{lidar}/{lid_files[oth_i[k]]}" if has_lidar else ""
            raws.append(RawFrame(seq, frame, t_frames[k] / 1e6, float(ins["lat"][j]), float(ins["lon"][j]),
                                 float(ins["alt"][j]), yaw_ned_to_enu(float(ins["yaw"][j])), image_rel, lidar_rel,
                                 f"{seq}/gps/ins.csv row t={ins['t_us'][j]}", image_format,
                                 scan_format if lidar_rel else ""))
        if not_good:
            log.warning("%s: %d frames use INS rows whose ins_status is not %s (good_ins_only=False)",
                        seq, not_good, GOOD_STATUS)
    return finish(raws, skipped)
