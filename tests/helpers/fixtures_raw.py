"""Small raw driving logs written in the real formats (KITTI-360, nuScenes, Oxford RobotCar) for reader tests.

Each writer returns what it wrote (the truth the tests compare against); sensor payloads are tiny but of the
right type (float32 point clouds); the KITTI-360 and RobotCar images are empty placeholder files (their readers only
locate them), nuScenes' are small JPEGs (its panorama is made from them).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
import utm

from datasets_tools.geodesy import oxts_to_pose
from datasets_tools.kitti360_format import (
    format_oxts,
    format_poses,
    format_timestamp,
    image_path,
    oxts_path,
    poses_path,
    velodyne_path,
)


def _touch(path: Path, data: bytes = b"") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


# ----------------------------------------------------------------------------------------------- KITTI-360
KITTI_SEQ_OXTS = "2013_05_28_drive_0000_sync"
KITTI_SEQ_POSES = "2013_05_28_drive_0002_sync"


def kitti_packet(k: int) -> list[float]:
    """A plausible OXTS packet near Karlsruhe for frame k (30 values)."""
    lat, lon = 48.9843445 + 2e-5 * k, 8.4295857 + 3e-5 * k
    vals = [lat, lon, 116.0 + 0.1 * k, 0.01, -0.02, -2.9 + 0.7 * k] + [0.0] * 18
    return vals + [0.05, 0.02, 4, 11, 5, 5]


def write_kitti360(root: Path) -> dict:
    """Two sequences. ``KITTI_SEQ_OXTS`` (frames 0-9, OXTS route): frame 2 has no pose, frame 3 a corrupt
    OXTS file (29 values), frame 4 no image, frame 5 OXTS (0, 0), frame 6 OXTS NaN latitude.
    ``KITTI_SEQ_POSES`` (frames 0-4, no oxts/ folder): timestamps from image_00 with no line for frame 4."""
    t0 = datetime(2013, 5, 28, 8, 46, 2, 990000)
    packets = {k: kitti_packet(k) for k in range(10)}
    packets[5][:2] = [0.0, 0.0]
    packets[6][0] = math.nan
    for k, p in packets.items():
        text = format_oxts(p)  # frame 6 is written with "nan" as its latitude
        if k == 3:
            text = " ".join(text.split()[:29]) + "\n"
        _touch(root / oxts_path(KITTI_SEQ_OXTS, k), text.encode())
        if k != 4:
            _touch(root / image_path(KITTI_SEQ_OXTS, k))
        _touch(root / velodyne_path(KITTI_SEQ_OXTS, k), np.zeros((3, 4), np.float32).tobytes())
    stamps = "".join(format_timestamp(t0 + timedelta(seconds=0.1 * k)) + "\n" for k in range(10))
    _touch(root / f"data_poses/{KITTI_SEQ_OXTS}/oxts/timestamps.txt", stamps.encode())
    posed = [k for k in range(10) if k != 2]
    poses = [oxts_to_pose(*(packets[k] if k not in (5, 6) else kitti_packet(k))[:6]) for k in posed]
    _touch(root / poses_path(KITTI_SEQ_OXTS), format_poses(np.array(posed), np.array(poses)).encode())

    world = {k: (120.0 * k - 300.0, -45.5 * k + 80.0, 117.0 + k, 0.4 * k - 1.0) for k in range(5)}
    pose_list = []
    for k, (x, y, z, yaw) in world.items():
        pose = np.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        pose[:3, 3] = [x, y, z]
        pose_list.append(pose)
        _touch(root / image_path(KITTI_SEQ_POSES, k))
        _touch(root / velodyne_path(KITTI_SEQ_POSES, k), np.zeros((3, 4), np.float32).tobytes())
    _touch(root / poses_path(KITTI_SEQ_POSES), format_poses(np.arange(5), np.array(pose_list)).encode())
    stamps = "".join(format_timestamp(t0 + timedelta(hours=1, seconds=0.1 * k)) + "\n" for k in range(4))
    _touch(root / f"data_2d_raw/{KITTI_SEQ_POSES}/image_00/timestamps.txt", stamps.encode())
    return {"packets": packets, "t0": t0, "world": world}


# ----------------------------------------------------------------------------------------------- nuScenes
NUSC_CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT",
                "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
NUSC_CHANNELS = (*NUSC_CAMERAS, "LIDAR_TOP")


def quat_z(yaw: float) -> list[float]:
    """nuScenes quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


# scene name -> (log location, [(x, y, z, quaternion w x y z), ...] of the LIDAR_TOP keyframe ego poses)
NUSC_SCENES = {
    "scene-0061": ("singapore-onenorth", [(120.0, 250.0, 0.2, quat_z(0.0)),
                                          (130.0, 252.0, 0.3, quat_z(math.pi / 2)),
                                          (411.3, 1290.7, 0.1, quat_z(-3 * math.pi / 4))]),
    "scene-0103": ("singapore-queenstown", [(800.0, 600.0, 1.5, quat_z(1.0)),
                                            (805.0, 603.0, 1.6, [math.cos(math.pi / 8), 0.0, 0.0,
                                                                 -math.sin(math.pi / 8)])]),  # yaw -pi/4
    "scene-0999": ("mars-base", [(10.0, 10.0, 0.0, quat_z(0.0))]),
}
NUSC_MISSING = ("scene-0103", 1, "CAM_FRONT")  # this keyframe's camera file is not on disk
NUSC_CAM_SIZE = (64, 36)  # width, height of the fixture's camera images (nuScenes: 1600 x 900, same aspect)
NUSC_CAM_STRIPE = 8  # the leftmost columns of every camera image are black (left-right orientation)
NUSC_CAM_COLOURS = {  # BGR, one per camera: which camera sits where in a panorama
    "CAM_FRONT": (0, 0, 255), "CAM_FRONT_LEFT": (0, 255, 0), "CAM_FRONT_RIGHT": (255, 0, 0),
    "CAM_BACK": (0, 255, 255), "CAM_BACK_LEFT": (255, 0, 255), "CAM_BACK_RIGHT": (255, 255, 0)}
# LIDAR_TOP mounted 1 m forward, 2 m up, its x axis along the car's y (90 deg about z): the sweeps' transforms
NUSC_LIDAR_CALIB = ([1.0, 0.0, 2.0], quat_z(math.pi / 2))
# float32 x 5 (x, y, z, intensity, ring) of every keyframe scan and of every sweep scan; the second point of
# each lies within 1 m of the sensor in x and y (the devkit's remove_close drops it)
NUSC_KEY_POINTS = np.array([[5.0, 0.0, 0.0, 10.0, 1.0], [0.5, -0.5, 0.0, 20.0, 2.0], [-3.0, 4.0, 1.0, 30.0, 3.0]],
                           np.float32)
NUSC_SWEEP_POINTS = np.array([[5.0, 0.0, 0.0, 40.0, 4.0], [0.2, 0.3, 0.0, 50.0, 5.0], [2.0, -7.0, 0.5, 60.0, 6.0]],
                             np.float32)
# the thirteen tables of a release, in the devkit's NuScenes.table_names order
NUSC_TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")
NUSC_CATEGORIES = {  # name -> (description, lidarseg index), as the release's category.json
    "human.pedestrian.adult": ("Adult subcategory.", 2),
    "vehicle.car": ("Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans.", 17),
}
NUSC_ATTRIBUTES = {
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "pedestrian.moving": "The human is moving.",
}
NUSC_VISIBILITY = {  # token -> (level, description), as the release's visibility.json
    "1": ("v0-40", "visibility of whole object is between 0 and 40%"),
    "2": ("v40-60", "visibility of whole object is between 40 and 60%"),
    "3": ("v60-80", "visibility of whole object is between 60 and 80%"),
    "4": ("v80-100", "visibility of whole object is between 80 and 100%"),
}
# scene k's instance is the (k mod 2)-th: (category, attribute, visibility token)
NUSC_INSTANCES = {"parked car": ("vehicle.car", "vehicle.parked", "4"),
                  "pedestrian": ("human.pedestrian.adult", "pedestrian.moving", "2")}
NUSC_MAP_MASK_SIZE = (48, 32)  # width, height (px) of every map's mask


def nusc_camera_image(ch: str) -> np.ndarray:
    """The fixture's image of camera ``ch`` (BGR): its colour, the leftmost columns black."""
    w, h = NUSC_CAM_SIZE
    img = np.empty((h, w, 3), np.uint8)
    img[:] = NUSC_CAM_COLOURS[ch]
    img[:, :NUSC_CAM_STRIPE] = 0
    return img


def write_nuscenes(root: Path, version: str = "v1.0-mini") -> dict:
    """A schema-true ``<version>/`` with all thirteen tables the devkit's ``NuScenes(version, root)`` loads
    (category, attribute, visibility, instance, sensor, calibrated_sensor, ego_pose, log, scene, sample,
    sample_data, sample_annotation, map) for :data:`NUSC_SCENES`: per sample seven keyframes (six camera
    JPEGs of :func:`nusc_camera_image`, a LIDAR_TOP scan of :data:`NUSC_KEY_POINTS`) and one LIDAR_TOP sweep
    (not a keyframe; a scan of :data:`NUSC_SWEEP_POINTS` in ``sweeps/LIDAR_TOP``) between samples, taken 2 m
    south of the next keyframe with its heading; every ego_pose token is its sample_data's (as in the release,
    which export_poses.py relies on); sample records are written out of order. Annotations: per scene one
    instance (of :data:`NUSC_INSTANCES`: category, attribute) with one sample_annotation per sample 10 m ahead of
    the ego, chained by prev / next; the category, attribute and visibility tables hold the records these
    refer to (the release's names, lidarseg indices and visibility levels). Maps: one ``map`` record per location
    (token the md5 of its name, ``log_tokens`` its logs, ``filename`` ``maps/<token>.png``: a small 8-bit
    semantic-prior mask, :data:`NUSC_MAP_MASK_SIZE`, written there). Returns the sample timestamps
    (``stamps``) and the map files by location (``maps``)."""
    tables = {name: [] for name in NUSC_TABLES}
    tables["category"] = [{"token": _md5(name), "name": name, "description": text, "index": index}
                          for name, (text, index) in NUSC_CATEGORIES.items()]
    tables["attribute"] = [{"token": _md5(name), "name": name, "description": text}
                           for name, text in NUSC_ATTRIBUTES.items()]
    tables["visibility"] = [{"token": token, "level": level, "description": text}
                            for token, (level, text) in NUSC_VISIBILITY.items()]
    maps: dict[str, dict] = {}
    for ch in NUSC_CHANNELS:
        lidar = ch.startswith("LIDAR")
        tables["sensor"].append({"token": f"sensor-{ch}", "channel": ch, "modality": "lidar" if lidar else "camera"})
        tables["calibrated_sensor"].append({
            "token": f"cs-{ch}", "sensor_token": f"sensor-{ch}",
            "translation": NUSC_LIDAR_CALIB[0] if lidar else [0.9, 0.0, 1.8],
            "rotation": NUSC_LIDAR_CALIB[1] if lidar else [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [] if lidar else [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]})
    jpegs = {ch: cv2.imencode(".jpg", nusc_camera_image(ch))[1].tobytes() for ch in NUSC_CAMERAS}
    stamps: dict[tuple[str, int], int] = {}
    last_sd: dict[str, dict] = {}
    for si, (name, (location, poses)) in enumerate(NUSC_SCENES.items()):
        log_token = f"log-{si}"
        tables["log"].append({"token": log_token, "logfile": f"n015-2018-07-2{si}-11-58-53+0800",
                              "vehicle": "n015", "date_captured": f"2018-07-2{si}", "location": location})
        sample_tokens = [f"sample-{si}-{k}" for k in range(len(poses))]
        tables["scene"].append({"token": f"scene-token-{si}", "name": name, "description": "fixture",
                                "log_token": log_token, "nbr_samples": len(poses),
                                "first_sample_token": sample_tokens[0],
                                "last_sample_token": sample_tokens[-1]})
        if location not in maps:  # one map per location, listing its logs
            maps[location] = {"token": _md5(location), "category": "semantic_prior",
                              "filename": f"maps/{_md5(location)}.png", "log_tokens": []}
            tables["map"].append(maps[location])
            _touch(root / maps[location]["filename"], _map_mask_png(len(maps)))
        maps[location]["log_tokens"].append(log_token)
        _add_instance(tables, si, poses, sample_tokens)
        last_sd.clear()
        for k, (x, y, z, q) in enumerate(poses):
            t = 1532402927647951 + 10_000_000 * si + 500_000 * k
            stamps[(name, k)] = t
            tables["sample"].append({"token": sample_tokens[k], "timestamp": t,
                                     "scene_token": f"scene-token-{si}",
                                     "prev": sample_tokens[k - 1] if k else "",
                                     "next": sample_tokens[k + 1] if k + 1 < len(poses) else ""})
            for ch in NUSC_CHANNELS:
                lidar = ch == "LIDAR_TOP"
                folder, ext = ("samples", ".pcd.bin" if lidar else ".jpg")
                token = f"sd-{si}-{k}-{ch}"
                pose = {"token": token, "timestamp": t,
                        "translation": [x, y, z] if lidar else [x + 0.7, y - 0.4, z],
                        "rotation": q if lidar else quat_z(2.5)}
                filename = f"{folder}/{ch}/{tables['log'][-1]['logfile']}__{ch}__{t}{ext}"
                _add_sd(tables, last_sd, ch, token, f"sample-{si}-{k}", t, pose, filename, True)
                if (name, k, ch) != NUSC_MISSING:
                    _touch(root / filename, NUSC_KEY_POINTS.tobytes() if lidar else jpegs[ch])
            if k + 1 < len(poses):  # a LIDAR_TOP sweep between keyframes, attached to the next sample
                token = f"sd-{si}-{k}-sweep"
                nx, ny, nz, nq = poses[k + 1]
                pose = {"token": token, "timestamp": t + 250_000, "translation": [nx, ny - 2.0, nz], "rotation": nq}
                filename = f"sweeps/LIDAR_TOP/{tables['log'][-1]['logfile']}__LIDAR_TOP__{t + 250_000}.pcd.bin"
                _add_sd(tables, last_sd, "LIDAR_TOP", token, f"sample-{si}-{k + 1}", t + 250_000, pose, filename,
                        False)
                _touch(root / filename, NUSC_SWEEP_POINTS.tobytes())
    tables["sample"].reverse()  # readers must follow first_sample_token / next, not the file order
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return {"stamps": stamps, "maps": {location: m["filename"] for location, m in maps.items()}}


def _md5(text: str) -> str:
    """A 32-hex token, as the release's."""
    return hashlib.md5(text.encode()).hexdigest()


def _map_mask_png(k: int) -> bytes:
    """A map's semantic-prior mask: 8-bit grey, 0 background, a 255 band of drivable surface (k rows down)."""
    w, h = NUSC_MAP_MASK_SIZE
    mask = np.zeros((h, w), np.uint8)
    mask[h // 2 - 2 + k: h // 2 + 2 + k] = 255
    return cv2.imencode(".png", mask)[1].tobytes()


def _add_instance(tables: dict, si: int, poses, sample_tokens: list[str]) -> None:
    """Scene si's instance: one sample_annotation per sample, 10 m ahead of the ego pose, chained."""
    category, attribute, visibility = list(NUSC_INSTANCES.values())[si % len(NUSC_INSTANCES)]
    instance = f"instance-{si}"
    tokens = [f"ann-{si}-{k}" for k in range(len(poses))]
    tables["instance"].append({"token": instance, "category_token": _md5(category), "nbr_annotations": len(tokens),
                               "first_annotation_token": tokens[0], "last_annotation_token": tokens[-1]})
    for k, (x, y, z, q) in enumerate(poses):
        w, _, _, qz = q
        yaw = 2 * math.atan2(qz, w)
        tables["sample_annotation"].append({
            "token": tokens[k], "sample_token": sample_tokens[k], "instance_token": instance,
            "visibility_token": visibility, "attribute_tokens": [_md5(attribute)],
            "translation": [x + 10.0 * math.cos(yaw), y + 10.0 * math.sin(yaw), z + 0.9],
            "size": [1.9, 4.6, 1.7] if category.startswith("vehicle") else [0.7, 0.6, 1.8], "rotation": q,
            "prev": tokens[k - 1] if k else "", "next": tokens[k + 1] if k + 1 < len(tokens) else "",
            "num_lidar_pts": 40 - 5 * k, "num_radar_pts": 2})


def _add_sd(tables, last_sd, ch, token, sample_token, t, pose, filename, key):
    tables["ego_pose"].append(pose)
    sd = {"token": token, "sample_token": sample_token, "ego_pose_token": pose["token"],
          "calibrated_sensor_token": f"cs-{ch}", "timestamp": t,
          "fileformat": "pcd" if ch.startswith("LIDAR") else "jpg", "is_key_frame": key,
          "height": 0 if ch.startswith("LIDAR") else NUSC_CAM_SIZE[1],
          "width": 0 if ch.startswith("LIDAR") else NUSC_CAM_SIZE[0],
          "filename": filename, "prev": last_sd[ch]["token"] if ch in last_sd else "", "next": ""}
    if ch in last_sd:
        last_sd[ch]["next"] = token
    last_sd[ch] = sd
    tables["sample_data"].append(sd)


# ----------------------------------------------------------------------------------------------- RobotCar
ROBOTCAR_MAIN = "2014-12-09-13-21-02"
ROBOTCAR_SMALL = "2015-02-03-08-45-10"
INS_HEADER = ["timestamp", "ins_status", "latitude", "longitude", "altitude", "northing", "easting", "down",
              "utm_zone", "velocity_north", "velocity_east", "velocity_down", "roll", "pitch", "yaw"]


def _write_ins(path: Path, t_us, lat, lon, yaw_ned, status) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(INS_HEADER)
        for t, a, b, y, s in zip(t_us, lat, lon, yaw_ned, status):
            e, n = utm.from_latlon(a, b)[:2] if math.isfinite(a) else (math.nan, math.nan)
            w.writerow([int(t), s, f"{a:.10f}", f"{b:.10f}", "110.25", f"{n:.4f}", f"{e:.4f}", "-110.25",
                        "30U", "1.2", "-0.3", "0.01", "0.002", "-0.004", f"{y:.9f}"])


def write_robotcar(root: Path, seed: int = 0) -> dict:
    """Two traversals. ``ROBOTCAR_MAIN``: INS at 50 Hz for 3 s (rows 60-79 INS_BAD_GPS_AGREEMENT), 40
    jittered camera images at ~16 Hz plus one 3.6 s after the start (beyond the INS), ``lms_front`` scans at
    50 Hz with jitter and a gap from 1.0 to 1.4 s (float64 N x 3), ``velodyne_left`` binary scans at 20 Hz
    (float32 4 x N), ``velodyne_right`` raw .png scans only, ``pointcloud_20m`` submaps at 1 Hz (float64
    4096 x 3 in [-1, 1]), ``mono_left`` images at 5 Hz; the INS row nearest to camera image 5 has a NaN
    latitude. ``ROBOTCAR_SMALL``: no LiDAR folder. Returns the written arrays."""
    rng = np.random.default_rng(seed)
    t0 = 1418131262000000
    ins_t = t0 + np.arange(151) * 20_000
    lat = 51.7600 + 2e-6 * np.arange(151)
    lon = -1.2600 + 3e-6 * np.arange(151)
    yaw_ned = (0.05 * np.arange(151)) % (2 * math.pi) - math.pi
    status = np.array(["INS_SOLUTION_GOOD"] * 151, dtype=object)
    status[60:80] = "INS_BAD_GPS_AGREEMENT"
    cam_t = t0 + np.arange(40) * 62_500 + rng.integers(-5000, 5000, 40)
    cam_t = np.append(cam_t, t0 + 3_600_000)
    nan_row = int(np.argmin(np.abs(ins_t - cam_t[5])))
    lat[nan_row] = math.nan
    yaw_ned[int(np.argmin(np.abs(ins_t - cam_t[0])))] = 0.0  # north -> ENU pi/2
    yaw_ned[int(np.argmin(np.abs(ins_t - cam_t[1])))] = math.pi / 2  # east -> ENU 0
    base = root / ROBOTCAR_MAIN
    _write_ins(base / "gps" / "ins.csv", ins_t, lat, lon, yaw_ned, status)
    for t in cam_t:
        _touch(base / "stereo" / "centre" / f"{t}.png")
    lms_t = t0 + np.arange(160) * 20_000 + rng.integers(-3000, 3000, 160)
    lms_t = lms_t[(lms_t < t0 + 1_000_000) | (lms_t > t0 + 1_400_000)]
    for t in lms_t:
        _touch(base / "lms_front" / f"{t}.bin", np.zeros((3, 3), np.float64).tobytes())
    velo_t = t0 + np.arange(64) * 50_000 + 1234
    for t in velo_t:
        _touch(base / "velodyne_left" / f"{t}.bin", rng.normal(0, 5, (4, 6)).astype("<f4").tobytes())
        _touch(base / "velodyne_right" / f"{t}.png", b"\x89PNG\r\n\x1a\n")  # raw scans: not decoded
    submap_t = t0 + np.array([500_000, 1_500_000, 2_500_000]) + 777
    for t in submap_t:
        _touch(base / "pointcloud_20m" / f"{t}.bin", rng.uniform(-1, 1, (4096, 3)).astype("<f8").tobytes())
    mono_t = t0 + np.arange(15) * 200_000 + 4321
    for t in mono_t:
        _touch(base / "mono_left" / f"{t}.png")
    _touch(base / "stereo" / "centre" / "notes.txt")  # not an image: ignored

    small = root / ROBOTCAR_SMALL
    t1 = 1422953110000000
    s_ins_t = t1 + np.arange(10) * 20_000
    _write_ins(small / "gps" / "ins.csv", s_ins_t, 51.7520 + 1e-6 * np.arange(10), -1.2450 + np.zeros(10),
               np.full(10, 1.0), ["INS_SOLUTION_GOOD"] * 10)
    s_cam_t = t1 + np.array([10_000, 70_000, 130_000])
    for t in s_cam_t:
        _touch(small / "stereo" / "centre" / f"{t}.png")
    return {"ins_t": ins_t, "lat": lat, "lon": lon, "yaw_ned": yaw_ned, "status": status, "cam_t": cam_t,
            "lms_t": np.sort(lms_t), "velo_t": velo_t, "submap_t": submap_t, "mono_t": mono_t, "nan_row": nan_row,
            "small_cam_t": s_cam_t,
            "small_ins_t": s_ins_t}


# ------------------------------------------------------------------------ RobotCar drives for end-to-end runs
ROBOTCAR_DRIVES = ("2019-01-10-11-46-21", "2019-01-10-12-32-52", "2019-01-11-13-24-51")
DRIVE_ORIGIN = (51.7600, -1.2600)  # lat, lon of the road's west end (Oxford)
DRIVE_FRAMES = 50  # camera images per drive, 4 m apart (8 m/s at 2 Hz)


def _enu_to_latlon(e, n):
    lat0, lon0 = DRIVE_ORIGIN
    return lat0 + np.asarray(n) / 111_320.0, lon0 + np.asarray(e) / (111_320.0 * math.cos(math.radians(lat0)))


def drive_scene(e: float, n: float, heading_enu: float, hw=(48, 64)) -> np.ndarray:
    """The camera's view at (e, n) facing ``heading_enu``: an [H, W, 3] uint8 RGB image whose colours
    change smoothly with the place (sky above, a place-coloured band below)."""
    h, w = hw
    cols = np.arange(w) - w / 2
    along = e * math.cos(heading_enu) + n * math.sin(heading_enu)
    phase = (e + 0.2 * cols[None, :] * math.cos(heading_enu)) / 25.0
    img = np.zeros((h, w, 3), np.float64)
    img[: h // 2] = (120, 170, 230)
    rows = np.arange(h - h // 2)[:, None] / (h - h // 2)
    img[h // 2:, :, 0] = 128 + 100 * np.sin(phase)
    img[h // 2:, :, 1] = 128 + 100 * np.cos(0.7 * phase + rows)
    img[h // 2:, :, 2] = 128 + 60 * np.sin(0.3 * phase + 0.01 * along)
    return np.clip(img, 0, 255).astype(np.uint8)


def bayer_mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """The single-channel raw image a sensor with this colour filter pattern records (pattern[0] at (0, 0),
    [1] at (0, 1), [2] at (1, 0), [3] at (1, 1), as the RobotCar SDK names them)."""
    out = np.zeros(rgb.shape[:2], rgb.dtype)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "rgb".index(pattern[k])]
    return out


def _posts(seed: int = 7) -> np.ndarray:
    """[P, 2] world positions (east, north) of posts on both sides of the road."""
    rng = np.random.default_rng(seed)
    e = rng.uniform(-40, 240, 90)
    n = rng.choice([-1, 1], 90) * rng.uniform(5, 14, 90)
    return np.column_stack([e, n])


def velodyne_scan(e: float, n: float, heading_enu: float, rng) -> np.ndarray:
    """[4, N] float32 (x forward, y left, z up, intensity) in the sensor frame: the posts within 40 m
    (vertical lines of points) and a ring of ground points, as the Radar RobotCar binaries store them."""
    posts = _posts()
    d = posts - (e, n)
    near = d[np.hypot(d[:, 0], d[:, 1]) < 40]
    c, s = math.cos(heading_enu), math.sin(heading_enu)
    pts = []
    for dx, dy in near:
        x, y = dx * c + dy * s, -dx * s + dy * c
        z = np.linspace(-1.8, 1.5, 12)
        pts.append(np.column_stack([np.full(12, x), np.full(12, y), z, np.full(12, 40.0)]))
    ang = rng.uniform(0, 2 * math.pi, 200)
    r = rng.uniform(4, 30, 200)
    pts.append(np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(200, -1.8), np.full(200, 5.0)]))
    return np.concatenate(pts).T.astype("<f4")


def write_robotcar_drives(root: Path, drives=ROBOTCAR_DRIVES, seed: int = 0) -> dict:
    """Several Radar RobotCar-layout traversals of one 200 m road (the second driven the other way, each
    1 m further north): ``gps/ins.csv`` at 50 Hz (NED yaw), ``stereo/centre`` Bayer-gbrg PNGs at 2 Hz and
    ``velodyne_left`` float32 4 x N binaries 5 ms after each image. Returns per drive the camera times,
    the positions (east, north from the road's west end, metres) and the ENU headings."""
    import cv2

    rng = np.random.default_rng(seed)
    truth = {}
    for k, seq in enumerate(drives):
        t0 = 1547100000000000 + k * 86_400_000_000 + 3_600_000_000 * k
        reverse = k % 2 == 1
        s = 4.0 * np.arange(DRIVE_FRAMES)
        e = 196.0 - s if reverse else s
        n = np.full(DRIVE_FRAMES, 1.0 * k)
        heading = math.pi if reverse else 0.0  # ENU
        cam_t = t0 + np.arange(DRIVE_FRAMES) * 500_000
        ins_t = t0 - 100_000 + np.arange(DRIVE_FRAMES * 25 + 10) * 20_000
        ins_e = np.interp(ins_t, cam_t, e)
        lat, lon = _enu_to_latlon(ins_e, np.full(len(ins_t), 1.0 * k))
        yaw_ned = np.full(len(ins_t), math.pi / 2 - heading)  # east: pi/2, west: -pi/2
        yaw_ned = (yaw_ned + math.pi) % (2 * math.pi) - math.pi
        _write_ins(root / seq / "gps" / "ins.csv", ins_t, lat, lon, yaw_ned, ["INS_SOLUTION_GOOD"] * len(ins_t))
        for j, t in enumerate(cam_t):
            path = root / seq / "stereo" / "centre" / f"{t}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), bayer_mosaic(drive_scene(e[j], n[j], heading), "gbrg"))
            _touch(root / seq / "velodyne_left" / f"{t + 5000}.bin", velodyne_scan(e[j], n[j], heading, rng).tobytes())
        truth[seq] = {"cam_t": cam_t, "e": e, "n": n, "heading": heading}
    return truth


def write_tile_pyramid(tiles: Path, lat: np.ndarray, lon: np.ndarray, zoom: int, maptypes=("satellite", "roadmap"),
                       margin_deg: float = 0.0008) -> int:
    """Random-texture 256 px tiles ``<maptype>/{z}/{x}/{y}.png`` covering the positions plus a margin (a
    local source for a build); returns the number of tiles per map type."""
    import cv2
    import mercantile

    box = (float(np.min(lon)) - margin_deg, float(np.min(lat)) - margin_deg, float(np.max(lon)) + margin_deg,
           float(np.max(lat)) + margin_deg)
    found = list(mercantile.tiles(*box, zooms=zoom))
    for m, maptype in enumerate(maptypes):
        for t in found:
            rng = np.random.default_rng((m, t.x, t.y))
            img = cv2.resize(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), (256, 256),
                             interpolation=cv2.INTER_LINEAR)
            path = tiles / maptype / str(t.z) / str(t.x) / f"{t.y}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), img)
    return len(found)
