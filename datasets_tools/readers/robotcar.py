"""Oxford RobotCar traversals -> the frames table.

Layout per traversal ``<root>/<traversal>/`` (e.g. ``2014-12-09-13-21-02``): ``gps/ins.csv`` (NovAtel INS at
50 Hz: timestamp in microseconds, ins_status, latitude, longitude, altitude, northing, easting, down,
utm_zone, velocity_north/east/down, roll, pitch, yaw in radians, NED: 0 = north, clockwise), camera
images ``<camera>/<timestamp>.png`` and LiDAR scans ``<lidar>/<timestamp>.bin|.png``. Frames are the camera
images; each takes the nearest INS row and the nearest LiDAR scan in time.
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import numpy as np

from ..frames import ReadResult, SkippedFrame
from ._common import RawFrame, finish, pick_sequences

log = logging.getLogger(__name__)

INS_COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "yaw")
GOOD_STATUS = "INS_SOLUTION_GOOD"
LIDAR_EXTS = (".bin", ".png")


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


def read(root: Path, sequences: list[str] | None = None, *, camera: str = "stereo/centre",
         lidar: str = "lms_front", every: int = 1, tolerance_s: float = 0.1,
         good_ins_only: bool = False) -> ReadResult:
    """Read RobotCar traversals.

    Frames are every ``every``-th camera image (frame = its index among all the traversal's images, so
    numbers do not depend on ``every``); timestamp = camera time in seconds. The nearest INS row and the
    nearest ``lidar`` scan must lie within ``tolerance_s`` seconds, else the frame is skipped with the gap.
    ``lidar=""`` or a traversal without that folder gives ``lidar = ""``. yaw is converted NED -> ENU
    (``pi/2 - yaw``). INS rows whose ins_status is not INS_SOLUTION_GOOD are used (a warning counts the
    frames that took one) unless ``good_ins_only``, which drops them before the association.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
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
        frames = np.arange(0, len(cam_t), every)
        cam_t = cam_t[frames]
        ins_i, ins_dt = nearest(ins["t_us"], cam_t)
        lidar_dir = root / seq / lidar if lidar else None
        has_lidar = lidar_dir is not None and lidar_dir.is_dir()
        if has_lidar:
            lid_t, lid_files = sensor_files(lidar_dir, LIDAR_EXTS)
            lid_i, lid_dt = nearest(lid_t, cam_t)
        not_good = 0
        for k, frame in enumerate(frames.tolist()):
            reason = None
            if ins_dt[k] > tol_us:
                what = "INS_SOLUTION_GOOD INS row" if good_ins_only else "INS row"
                reason = (f"no {what} within {tolerance_s} s of camera {cam_t[k]} "
                          f"(nearest {ins_dt[k] / 1e6:.3f} s)")
            elif has_lidar and lid_dt[k] > tol_us:
                reason = (f"no {lidar} scan within {tolerance_s} s of camera {cam_t[k]} "
                          f"(nearest {lid_dt[k] / 1e6:.3f} s)")
            if reason:
                skipped.append(SkippedFrame(seq, frame, reason))
                continue
            j = ins_i[k]
            not_good += ins["status"][j] != GOOD_STATUS
            lidar_rel = f"{seq}/{lidar}/{lid_files[lid_i[k]]}" if has_lidar else ""
            raws.append(RawFrame(seq, frame, cam_t[k] / 1e6, float(ins["lat"][j]), float(ins["lon"][j]),
                                 float(ins["alt"][j]), math.pi / 2 - float(ins["yaw"][j]),
                                 f"{seq}/{camera}/{cam_files[frames[k]]}", lidar_rel,
                                 f"{seq}/gps/ins.csv row t={ins['t_us'][j]}"))
        if not_good:
            log.warning("%s: %d frames use INS rows whose ins_status is not %s (good_ins_only=False)",
                        seq, not_good, GOOD_STATUS)
    return finish(raws, skipped)
