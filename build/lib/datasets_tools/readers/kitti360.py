"""KITTI-360 (and synthtown, which writes the same raw layout) -> the frames table.

Frames are the indices of ``data_poses/<seq>/poses.txt`` (KITTI-360 poses only part of the raw frames;
frames without a pose are not frames here). Position and heading come from the OXTS packets
``data_poses/<seq>/oxts/data/<frame:010>.txt`` when that folder exists, else from ``poses.txt`` through
KITTI-360's scaled Mercator world frame (``geodesy.KITTI360_FRAME``); the two routes agree to the
precision of the files. OXTS yaw is already ENU (0 = east, counter-clockwise).
"""

from __future__ import annotations

from pathlib import Path

from ..frames import ReadResult, SkippedFrame
from ..geodesy import poses_to_positions
from ..kitti360_format import (
    TimestampSeconds,
    image_path,
    oxts_path,
    poses_path,
    read_oxts,
    read_poses,
    velodyne_path,
)
from ._common import RawFrame, finish, missing_file, pick_sequences

PREFER = ("oxts", "poses")


def available_sequences(root: Path) -> list[str]:
    """Sequence names: the folders under ``data_poses/``."""
    poses_root = Path(root) / "data_poses"
    if not poses_root.is_dir():
        raise FileNotFoundError(f"{root}: no data_poses/ folder; not a KITTI-360 raw layout")
    return sorted(p.name for p in poses_root.iterdir() if p.is_dir())


def read_timestamps(root: Path, seq: str, camera: str) -> tuple[str | None, list[str]]:
    """(relative path, lines) of the first timestamps file: OXTS, else the camera's; line k = frame k."""
    for relpath in (f"data_poses/{seq}/oxts/timestamps.txt", f"data_2d_raw/{seq}/{camera}/timestamps.txt"):
        if (root / relpath).is_file():
            return relpath, (root / relpath).read_text().splitlines()
    return None, []


def unposed_frames(root: Path, seq: str, camera: str, posed: set[int]) -> list[int]:
    """Raw frames (an image or an OXTS file on disk) that ``poses.txt`` leaves out."""
    found: set[int] = set()
    for folder in (root / f"data_2d_raw/{seq}/{camera}/data_rect", root / f"data_poses/{seq}/oxts/data"):
        if folder.is_dir():
            found.update(int(p.stem) for p in folder.iterdir() if p.stem.isdigit())
    return sorted(found - posed)


def _timestamp(lines: list[str], relpath: str | None, frame: int,
               seconds: TimestampSeconds) -> tuple[float | None, str | None]:
    """Seconds since the epoch (the file's wall-clock read as UTC), or a skip reason."""
    if relpath is None:
        return None, "no timestamps file (oxts/timestamps.txt or the camera's timestamps.txt)"
    if frame >= len(lines) or not lines[frame].strip():
        return None, f"{relpath}: no timestamp line for frame {frame}"
    try:
        return seconds(lines[frame]), None
    except ValueError as e:
        return None, f"{relpath} line {frame + 1}: bad timestamp {lines[frame]!r} ({e})"


def _oxts_position(root: Path, seq: str, frame: int):
    """(lat, lon, alt, yaw) in degrees, metres, radians from the frame's OXTS packet, or a skip reason."""
    relpath = oxts_path(seq, frame)
    if not (root / relpath).is_file():
        return None, f"OXTS file missing: {relpath}"
    try:
        packet = read_oxts(root / relpath)
    except (ValueError, OSError) as e:
        return None, f"corrupt OXTS file: {e}"
    lat, lon, alt, _roll, _pitch, yaw = packet[:6]
    return (float(lat), float(lon), float(alt), float(yaw)), None


def read(root: Path, sequences: list[str] | None = None, *, camera: str = "image_00",
         prefer: str = "oxts", check_files: bool = True) -> ReadResult:
    """Read a KITTI-360 raw layout.

    ``camera``: the image folder under ``data_2d_raw/<seq>/`` (``data_rect`` images). ``prefer``: ``"oxts"``
    uses the OXTS packets of a sequence when its ``oxts/data`` folder exists (else its poses), ``"poses"``
    always derives lat/lon/alt/yaw from ``poses.txt``. A frame whose OXTS file is missing or corrupt, whose
    timestamp line is missing, or (``check_files``) whose image or Velodyne file is missing is skipped with
    the reason; so is a raw frame (image or OXTS file) that ``poses.txt`` leaves out. A missing or malformed
    ``poses.txt`` is an error naming the file.
    """
    if prefer not in PREFER:
        raise ValueError(f"prefer must be one of {PREFER}, got {prefer!r}")
    root = Path(root)
    seqs = pick_sequences(available_sequences(root), sequences, root, "KITTI-360 sequence")
    raws: list[RawFrame] = []
    skipped: list[SkippedFrame] = []
    seconds = TimestampSeconds()
    for seq in seqs:
        if not (root / poses_path(seq)).is_file():
            raise FileNotFoundError(f"{root / poses_path(seq)}: missing "
                                    "(KITTI-360 frames are keyed on poses.txt)")
        frames, poses = read_poses(root / poses_path(seq))
        use_oxts = prefer == "oxts" and (root / f"data_poses/{seq}/oxts/data").is_dir()
        ts_path, ts_lines = read_timestamps(root, seq, camera)
        skipped += [SkippedFrame(seq, f, f"no pose in {poses_path(seq)}")
                    for f in unposed_frames(root, seq, camera, set(frames.tolist()))]
        # without OXTS, every position comes from poses.txt: converted for the whole sequence at once
        from_poses = None if use_oxts else list(zip(*poses_to_positions(poses)))
        for k, frame in enumerate(frames.tolist()):
            image, lidar = image_path(seq, frame, camera), velodyne_path(seq, frame)
            t, reason = _timestamp(ts_lines, ts_path, frame, seconds)
            if reason is None:
                pos, reason = _oxts_position(root, seq, frame) if use_oxts else (from_poses[k], None)
            if reason is None and check_files:
                reason = missing_file(root, image, "image") or missing_file(root, lidar, "Velodyne")
            if reason is not None:
                skipped.append(SkippedFrame(seq, frame, reason))
                continue
            lat, lon, alt, yaw = pos
            source = oxts_path(seq, frame) if use_oxts else f"{poses_path(seq)} frame {frame}"
            raws.append(RawFrame(seq, frame, t, lat, lon, alt, yaw, image, lidar, source))
    return finish(raws, skipped)
