"""nuScenes JSON tables -> the frames table (one row per keyframe sample).

nuScenes has no GNSS: the devkit's ``python-sdk/nuscenes/scripts/export_poses.py`` turns the map-frame
ego translation into lat/lon by placing the map origin at a reference coordinate (the south-west corner of
each map) and moving ``hypot(x, y)`` metres along the bearing of (x east, y north) on a sphere of radius
6378137 m. This reader reproduces that formula (:func:`get_coordinate`, :func:`derive_latlon`) so its
positions match the devkit's. The ego pose is the one of the LIDAR_TOP keyframe; yaw is the heading of the
vehicle's x axis in the (ENU) map frame.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from scipy.spatial.transform import Rotation

from ..frames import ReadResult, SkippedFrame
from ._common import RawFrame, finish, missing_file, pick_sequences

# export_poses.py: EARTH_RADIUS_METERS and REFERENCE_COORDINATES (lat, lon of each map's south-west corner).
EARTH_RADIUS_METERS = 6.378137e6
REFERENCE_COORDINATES = {
    "boston-seaport": (42.336849169438615, -71.05785369873047),
    "singapore-onenorth": (1.2882100868743724, 103.78475189208984),
    "singapore-hollandvillage": (1.2993652317780957, 103.78217697143555),
    "singapore-queenstown": (1.2782562240223188, 103.76741409301758),
}
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"
TABLES = ("scene", "log", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")


def get_coordinate(ref_lat: float, ref_lon: float, bearing: float, dist: float) -> tuple[float, float]:
    """Destination point (degrees) ``dist`` metres from (ref_lat, ref_lon) along ``bearing`` (radians,
    clockwise from north) on the devkit's sphere: export_poses.py ``get_coordinate``, same formula
    (movable-type.co.uk "destination point given distance and bearing")."""
    lat, lon = math.radians(ref_lat), math.radians(ref_lon)
    angular = dist / EARTH_RADIUS_METERS
    target_lat = math.asin(math.sin(lat) * math.cos(angular)
                           + math.cos(lat) * math.sin(angular) * math.cos(bearing))
    target_lon = lon + math.atan2(math.sin(bearing) * math.sin(angular) * math.cos(lat),
                                  math.cos(angular) - math.sin(lat) * math.sin(target_lat))
    return math.degrees(target_lat), math.degrees(target_lon)


def derive_latlon(location: str, x: float, y: float) -> tuple[float, float]:
    """Map-frame (x east, y north) metres of ``location`` -> (lat, lon) degrees, as export_poses.py
    ``derive_latlon``. The devkit's bearing is ``atan(x / y)``; ``atan2(x, y)`` is the same for the y > 0 of
    every map position (the origin is the map's south-west corner) and stays right (no division by zero,
    no half-plane flip) for y <= 0."""
    if location not in REFERENCE_COORDINATES:
        raise KeyError(location)
    ref_lat, ref_lon = REFERENCE_COORDINATES[location]
    return get_coordinate(ref_lat, ref_lon, math.atan2(x, y), math.hypot(x, y))


def yaw_of_quaternion(q_wxyz) -> float:
    """ENU heading (radians) of the rotated x axis for a nuScenes quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    if not all(math.isfinite(v) for v in (w, x, y, z)) or math.hypot(w, x, y, z) == 0.0:
        raise ValueError(f"invalid quaternion {q_wxyz}")
    axis = Rotation.from_quat([x, y, z, w]).apply([1.0, 0.0, 0.0])
    return math.atan2(axis[1], axis[0])


def load_table(root: Path, version: str, name: str) -> dict[str, dict]:
    """``<root>/<version>/<name>.json`` -> {token: record}; a missing or malformed table is an error."""
    path = root / version / f"{name}.json"
    if not path.is_file():
        versions = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []
        raise FileNotFoundError(f"{path}: nuScenes table missing (version folders under {root}: "
                                f"{', '.join(versions) or 'none'})")
    try:
        rows = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from e
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "token" in r for r in rows):
        raise ValueError(f"{path}: expected a list of records, each with a 'token'")
    return {r["token"]: r for r in rows}


def _field(table: dict, token: str, key: str, name: str):
    try:
        return table[token][key]
    except KeyError as e:
        raise ValueError(f"nuScenes {name} table: no record or field for token {token!r} ({e})") from e


class _Tables:
    """The loaded tables and the (sample, channel) -> keyframe sample_data index."""

    def __init__(self, root: Path, version: str):
        for name in TABLES:
            setattr(self, name, load_table(root, version, name))
        self.keyframes: dict[tuple[str, str], dict] = {}
        for sd in self.sample_data.values():
            if not sd.get("is_key_frame", False):
                continue
            sensor_token = _field(self.calibrated_sensor, sd["calibrated_sensor_token"], "sensor_token",
                                  "calibrated_sensor")
            channel = _field(self.sensor, sensor_token, "channel", "sensor")
            self.keyframes[(sd["sample_token"], channel)] = sd

    def samples_of(self, scene: dict) -> list[dict]:
        """The scene's samples in time order (first_sample_token, then ``next``)."""
        out, seen, token = [], set(), scene["first_sample_token"]
        while token:
            if token in seen:
                raise ValueError(f"nuScenes sample table: 'next' pointers of scene {scene['name']} loop")
            seen.add(token)
            if token not in self.sample:
                raise ValueError(f"nuScenes sample table: no sample {token!r} (scene {scene['name']})")
            out.append(self.sample[token])
            token = out[-1]["next"]
        return out


def _frame(tables: _Tables, root: Path, seq: str, index: int, sample: dict, location: str,
           camera: str, check_files: bool) -> tuple[RawFrame | None, str | None]:
    if location not in REFERENCE_COORDINATES:
        return None, f"unknown nuScenes location {location!r} (known: {', '.join(REFERENCE_COORDINATES)})"
    lidar_sd = tables.keyframes.get((sample["token"], LIDAR))
    cam_sd = tables.keyframes.get((sample["token"], camera))
    if lidar_sd is None or cam_sd is None:
        return None, f"sample {sample['token']}: no {LIDAR if lidar_sd is None else camera} keyframe"
    pose = tables.ego_pose.get(lidar_sd["ego_pose_token"])
    if pose is None:
        return None, f"ego_pose {lidar_sd['ego_pose_token']!r} of sample_data {lidar_sd['token']!r} missing"
    if check_files:
        reason = (missing_file(root, cam_sd["filename"], camera)
                  or missing_file(root, lidar_sd["filename"], LIDAR))
        if reason:
            return None, reason
    x, y, z = (float(v) for v in pose["translation"])
    try:
        yaw = yaw_of_quaternion(pose["rotation"])
    except ValueError as e:
        return None, f"ego_pose {pose['token']!r}: {e}"
    finite = math.isfinite(x) and math.isfinite(y)
    lat, lon = derive_latlon(location, x, y) if finite else (math.nan, math.nan)
    return RawFrame(seq, index, sample["timestamp"] / 1e6, lat, lon, z, yaw,
                    cam_sd["filename"], lidar_sd["filename"], f"ego_pose {pose['token']}"), None


def read(root: Path, sequences: list[str] | None = None, *, version: str = "v1.0-trainval",
         camera: str = "CAM_FRONT", check_files: bool = True) -> ReadResult:
    """Read nuScenes keyframes from ``<root>/<version>/*.json``.

    seq = scene name, frame = index of the sample in its scene, timestamp = sample time in seconds,
    image = the ``camera`` keyframe file, lidar = the LIDAR_TOP keyframe ``.pcd.bin`` (float32 x 5), alt = ego
    z (metres, map frame). A sample of an unknown location, without both keyframes, or (``check_files``)
    whose files are missing is skipped with the reason.
    """
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
    root = Path(root)
    tables = _Tables(root, version)
    scenes = {s["name"]: s for s in tables.scene.values()}
    names = pick_sequences(list(scenes), sequences, root / version, "nuScenes scene")
    raws: list[RawFrame] = []
    skipped: list[SkippedFrame] = []
    for name in names:
        scene = scenes[name]
        location = _field(tables.log, scene["log_token"], "location", "log")
        for index, sample in enumerate(tables.samples_of(scene)):
            raw, reason = _frame(tables, root, name, index, sample, location, camera, check_files)
            if raw is None:
                skipped.append(SkippedFrame(name, index, reason))
            else:
                raws.append(raw)
    return finish(raws, skipped)


def keyframe_files(root: Path, version: str = "v1.0-trainval") -> dict[tuple[str, int], dict[str, str]]:
    """{(scene name, sample index): {channel: file}} for the six cameras and LIDAR_TOP of every keyframe:
    the other camera paths of the rows :func:`read` returns (which carry one camera)."""
    tables = _Tables(Path(root), version)
    out = {}
    for scene in tables.scene.values():
        for index, sample in enumerate(tables.samples_of(scene)):
            found = {ch: tables.keyframes.get((sample["token"], ch)) for ch in (*CAMERAS, LIDAR)}
            out[(scene["name"], index)] = {ch: sd["filename"] for ch, sd in found.items() if sd is not None}
    return out


__all__ = [
    "CAMERAS",
    "REFERENCE_COORDINATES",
    "derive_latlon",
    "get_coordinate",
    "keyframe_files",
    "read",
    "yaw_of_quaternion",
]
