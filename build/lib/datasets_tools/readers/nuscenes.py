"""nuScenes JSON tables -> the frames table (one row per keyframe sample), and nuScenes-AG's ground files.

Positions. nuScenes has no GNSS: the devkit's ``python-sdk/nuscenes/scripts/export_poses.py`` turns the
map-frame ego translation into lat/lon by placing the map origin at a reference coordinate (the south-west
corner of each map, :data:`REFERENCE_COORDINATES`, chosen by the ``location`` of the scene's log) and
moving ``hypot(x, y)`` metres along the bearing of (x east, y north) on a sphere of radius 6378137 m. By
default (``positions=devkit``) this reader reproduces that formula (:func:`get_coordinate`,
:func:`derive_latlon`) so its positions match the devkit's. The sphere's equatorial radius makes a metre
north 0.67 % too few degrees near the equator (0.2 % in Boston): across a map that is up to ~25 m in
Singapore and ~6 m in Boston from the same distance and bearing on the WGS84 ellipsoid, which
``positions=wgs84`` uses instead (:func:`derive_latlon_wgs84`). ``positions=official`` places them as the
official AGPlace code does (:func:`derive_latlon_official`): the map translation added to the UTM
coordinates of the same reference corner, Boston's turned 1.5 degrees clockwise first; it is within
~2.5 m of ``wgs84`` in Singapore and ~7 m in Boston. The ego pose is the one of the LIDAR_TOP keyframe;
yaw is the heading of the vehicle's x axis in the (ENU) map frame (with ``official``, Boston's turned the
same 1.5 degrees).

Camera. ``camera`` is one of the six cameras (its keyframe JPEG is the frame's image, read in place) or
``panorama``: the six keyframe images, each resized to ``panorama_height`` pixels high (aspect kept: a
1600 x 900 camera becomes 341 x 192) and put side by side in ``panorama_cameras`` order, one file per
frame that ``datasets_tools build`` writes into the dataset (``ground/panorama/<scene>/<frame>.jpg``;
:mod:`datasets_tools.derived`). The default order, front-left, front, front-right, back-left, back,
back-right, is the official AGPlace code's (its nuScenes run's ``--camnames fl_f_fr_bl_b_br``): the front
three left to right, then the back three in the vehicle's left-to-right order, which is not a continuous
sweep of the horizon (the back row is mirrored: for that, give
``CAM_FRONT_LEFT,CAM_FRONT,CAM_FRONT_RIGHT,CAM_BACK_RIGHT,CAM_BACK,CAM_BACK_LEFT``). That code also resizes
each camera to 192 px high and concatenates them along the width, which ``panorama_height=192`` gives.

LiDAR. The frame's cloud is its LIDAR_TOP keyframe (``samples/LIDAR_TOP/*.pcd.bin``, float32 x 5), as the
official code uses one cloud per keyframe. With ``lidar_sweeps=N`` (N > 1) the build writes instead the
keyframe plus the N - 1 LIDAR_TOP sample_data before it (the 20 Hz sweeps in ``sweeps/LIDAR_TOP/``, and an
earlier keyframe once the chain reaches it), each moved into the keyframe's LiDAR frame through the ego
poses and the sensor calibration, as the devkit's ``LidarPointCloud.from_file_multisweep`` does: the points
within ``lidar_min_distance`` metres of the sensor in x and in y (the car's own) removed from every sweep,
and the fifth value of each point the sweep's time lag behind the keyframe in seconds (in place of the ring
index, which agplace does not read). The cloud stays in the LiDAR's own axes, which on nuScenes' car are
a quarter turn from the vehicle's (LIDAR_TOP's x points to the car's right): the reader gives each scene's
LIDAR_TOP ``calibrated_sensor`` (translation and rotation in the ego frame, x forward, y left, z up at the
rear axle, the point whose position becomes lat/lon) as ``ReadResult.lidar_to_vehicle``, the build records
it in meta.json, and the loader and the geometric baseline turn the cloud into the vehicle frame with it.

Splits. ``ReadResult.splits`` offers two scene splits by name for ``build --split``: ``official``, the
paper's (its code trains on every scene of ``v1.0-trainval`` and tests on ``v1.0-test``: read both with
``version=v1.0-trainval,v1.0-test``), and ``train-val``, the devkit's 700 train / 150 val scenes of
``v1.0-trainval`` (val as test; for ``v1.0-mini`` its 8 / 2 mini scenes). The scene lists are the devkit's
(:mod:`datasets_tools.readers.nuscenes_splits`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..derived import DerivedError, DerivedFiles
from ..frames import ReadResult, SequenceSplit, SkippedFrame
from . import nuscenes_splits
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
PANORAMA = "panorama"
PANORAMA_CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
"""The official AGPlace code's order (``--camnames fl_f_fr_bl_b_br``)."""
PANORAMA_FORMATS = {"jpg": ".jpg", "png": ".png"}
JPEG_QUALITY = 95
LIDAR = "LIDAR_TOP"
MOUNTING_TOLERANCE = 1e-9
"""Keyframes of one scene whose LIDAR_TOP calibrations differ by more than this (any matrix entry) are
not the one sensor mounting the dataset records per scene."""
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


OFFICIAL_ROTATION_DEG = {"boston-seaport": 1.5}
"""The official AGPlace code turns these maps' translations clockwise by so many degrees before adding them
to the reference corner's UTM coordinates."""
POSITIONS = ("devkit", "wgs84", "official")
_WGS84 = None


def derive_latlon_wgs84(location: str, x: float, y: float) -> tuple[float, float]:
    """The devkit's construction (``hypot(x, y)`` metres from the map's reference corner along the bearing
    of (x east, y north)) on the WGS84 ellipsoid instead of its sphere (pyproj's geodesic)."""
    global _WGS84
    if _WGS84 is None:
        from pyproj import Geod

        _WGS84 = Geod(ellps="WGS84")
    ref_lat, ref_lon = REFERENCE_COORDINATES[location]
    if x == 0.0 and y == 0.0:
        return ref_lat, ref_lon
    lon, lat, _ = _WGS84.fwd(ref_lon, ref_lat, math.degrees(math.atan2(x, y)), math.hypot(x, y))
    return float(lat), float(lon)


def derive_latlon_official(location: str, x: float, y: float) -> tuple[float, float]:
    """As the official AGPlace code: the map translation (turned clockwise by
    :data:`OFFICIAL_ROTATION_DEG` for Boston) added to the UTM easting and northing of the reference corner,
    back to lat/lon in that corner's zone."""
    import utm

    ref_lat, ref_lon = REFERENCE_COORDINATES[location]
    e0, n0, number, letter = utm.from_latlon(ref_lat, ref_lon)
    a = math.radians(OFFICIAL_ROTATION_DEG.get(location, 0.0))
    dx, dy = x * math.cos(a) + y * math.sin(a), -x * math.sin(a) + y * math.cos(a)
    lat, lon = utm.to_latlon(e0 + dx, n0 + dy, number, letter, strict=False)
    return float(lat), float(lon)


LATLON = {"devkit": derive_latlon, "wgs84": derive_latlon_wgs84, "official": derive_latlon_official}


def rotation_of_quaternion(q_wxyz) -> Rotation:
    """The rotation of a nuScenes quaternion (w, x, y, z); ValueError for a non-finite or zero one."""
    w, x, y, z = (float(v) for v in q_wxyz)
    if not all(math.isfinite(v) for v in (w, x, y, z)) or math.hypot(w, x, y, z) == 0.0:
        raise ValueError(f"invalid quaternion {list(q_wxyz)}")
    return Rotation.from_quat([x, y, z, w])


def yaw_of_quaternion(q_wxyz) -> float:
    """ENU heading (radians) of the rotated x axis for a nuScenes quaternion (w, x, y, z)."""
    axis = rotation_of_quaternion(q_wxyz).apply([1.0, 0.0, 0.0])
    return math.atan2(axis[1], axis[0])


def transform_matrix(translation, rotation_wxyz, inverse: bool = False) -> np.ndarray:
    """The 4 x 4 homogeneous matrix of a nuScenes pose (translation, quaternion w x y z), or of its inverse:
    the devkit's ``geometry_utils.transform_matrix``."""
    r = rotation_of_quaternion(rotation_wxyz).as_matrix()
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ValueError(f"invalid translation {list(translation)}")
    m = np.eye(4)
    if inverse:
        m[:3, :3], m[:3, 3] = r.T, -r.T @ t
    else:
        m[:3, :3], m[:3, 3] = r, t
    return m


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
    """The loaded tables of one version and the (sample, channel) -> keyframe sample_data index."""

    def __init__(self, root: Path, version: str):
        self.version = version
        for name in TABLES:
            setattr(self, name, load_table(root, version, name))
        self.keyframes: dict[tuple[str, str], dict] = {}
        for sd in self.sample_data.values():
            if not sd.get("is_key_frame", False):
                continue
            self.keyframes[(sd["sample_token"], self.channel(sd))] = sd

    def channel(self, sd: dict) -> str:
        sensor_token = _field(self.calibrated_sensor, sd["calibrated_sensor_token"], "sensor_token",
                              "calibrated_sensor")
        return _field(self.sensor, sensor_token, "channel", "sensor")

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

    def sensor_to_global(self, sd: dict) -> np.ndarray:
        """4 x 4: the sample_data's sensor frame -> the map frame (ego pose x calibration)."""
        pose = self.ego_pose.get(sd["ego_pose_token"])
        cs = self.calibrated_sensor.get(sd["calibrated_sensor_token"])
        if pose is None or cs is None:
            what = "ego_pose" if pose is None else "calibrated_sensor"
            raise ValueError(f"{what} of sample_data {sd['token']!r} missing")
        return transform_matrix(pose["translation"], pose["rotation"]) @ transform_matrix(cs["translation"],
                                                                                          cs["rotation"])


# ----------------------------------------------------------------------------------------------- panorama
@dataclass(frozen=True)
class PanoramaRecipe:
    files: tuple[str, ...]  # the cameras' keyframe images, left to right, relative to the raw root
    heights: tuple[int, ...]  # their heights as the sample_data table gives them (0: unknown)
    height: int  # the panorama's
    fmt: str  # "jpg" or "png"


_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def read_camera(path: Path, height: int, table_height: int = 0) -> np.ndarray:
    """A camera image (BGR uint8) resized to ``height`` pixels high, its aspect kept (width rounded). A JPEG
    at least twice as high as needed is decoded at 1/2, 1/4 or 1/8 scale (libjpeg's DCT scaling: no
    larger than it must be, still at least ``height`` high) before the area resize."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DerivedError(f"{path}: camera image unreadable ({e.strerror or e})") from None
    tail = data.rstrip(b"\0")
    if (data.startswith(b"\xff\xd8") and not tail.endswith(b"\xff\xd9")) or (
            data.startswith(b"\x89PNG") and not tail.endswith(b"IEND\xaeB`\x82")):
        raise DerivedError(f"{path}: camera image truncated")
    buf = np.frombuffer(data, np.uint8)
    factor = max((f for f in _REDUCED if table_height and table_height / f >= height), default=1)
    img = cv2.imdecode(buf, _REDUCED[factor]) if factor > 1 else None
    if img is None or img.shape[0] < height:  # the table's height was wrong, or no reduction
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise DerivedError(f"{path}: camera image not decodable")
    h, w = img.shape[:2]
    size = (max(1, int(round(w * height / h))), height)
    if size != (w, h):
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if h > height else cv2.INTER_LINEAR)
    return img


def make_panorama(root: Path, recipe: PanoramaRecipe) -> bytes:
    """The panorama of one frame: every camera ``recipe.height`` px high, side by side, encoded."""
    pano = cv2.hconcat([read_camera(Path(root) / f, recipe.height, h) for f, h in zip(recipe.files, recipe.heights)])
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if recipe.fmt == "jpg" else []
    ok, buf = cv2.imencode(PANORAMA_FORMATS[recipe.fmt], pano, params)
    if not ok:
        raise DerivedError(f"panorama of {recipe.files[0]}: encoding failed")
    return buf.tobytes()


# ----------------------------------------------------------------------------------------------- sweeps
@dataclass(frozen=True)
class SweepsRecipe:
    files: tuple[str, ...]  # the keyframe's scan first, then the earlier ones, relative to the raw root
    transforms: np.ndarray  # [n, 4, 4]: each scan's sensor frame -> the keyframe's sensor frame
    lags: tuple[float, ...]  # seconds each scan is older than the keyframe (0 for the keyframe)
    min_distance: float


def make_sweeps(root: Path, recipe: SweepsRecipe) -> bytes:
    """The accumulated cloud of one frame as float32 x 5 (x, y, z, intensity, time lag) in the keyframe's
    LiDAR frame (``from_file_multisweep``: close points removed per scan before it is moved)."""
    from agplace.data.io import SampleError, load_points

    parts = []
    r = recipe.min_distance
    for name, m, lag in zip(recipe.files, recipe.transforms, recipe.lags):
        try:
            pts = load_points(Path(root) / name)
        except SampleError as e:
            raise DerivedError(str(e)) from None
        pts = pts[~((np.abs(pts[:, 0]) < r) & (np.abs(pts[:, 1]) < r))]
        out = np.empty((len(pts), 5), dtype=np.float32)
        out[:, :3] = pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        out[:, 3] = pts[:, 3]
        out[:, 4] = lag
        parts.append(out)
    cloud = np.concatenate(parts)
    if not len(cloud):
        raise DerivedError(f"{recipe.files[0]}: no point left farther than {r} m from the sensor in "
                           f"{len(recipe.files)} scans")
    return cloud.tobytes()


def _sweeps_recipe(tables: _Tables, key_sd: dict, n: int, min_distance: float) -> SweepsRecipe:
    """The keyframe and the n - 1 LIDAR_TOP sample_data before it (``prev`` pointers), each with its
    transform into the keyframe's sensor frame and its time lag (``ValueError`` naming what is missing)."""
    ref_inv = np.linalg.inv(tables.sensor_to_global(key_sd))
    files, transforms, lags = [], [], []
    sd = key_sd
    for _ in range(n):
        files.append(sd["filename"])
        transforms.append(ref_inv @ tables.sensor_to_global(sd))
        lags.append((key_sd["timestamp"] - sd["timestamp"]) / 1e6)
        if not sd.get("prev"):
            break
        prev = tables.sample_data.get(sd["prev"])
        if prev is None:
            raise ValueError(f"sample_data {sd['prev']!r} (prev of {sd['token']!r}) missing")
        sd = prev
    return SweepsRecipe(tuple(files), np.stack(transforms), tuple(lags), float(min_distance))


# ----------------------------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class _Options:
    cameras: tuple[str, ...]  # the frame's image: one camera, or the panorama's
    positions: str
    panorama: DerivedFiles | None
    sweeps: DerivedFiles | None
    lidar_sweeps: int
    lidar_min_distance: float
    check_files: bool
    mountings: dict = field(default_factory=dict)  # (seq, index) -> the keyframe LiDAR's 4 x 4 in the ego frame


def _frame(tables: _Tables, root: Path, seq: str, index: int, sample: dict, location: str,
           opt: _Options) -> tuple[RawFrame | None, str | None]:
    if location not in REFERENCE_COORDINATES:
        return None, f"unknown nuScenes location {location!r} (known: {', '.join(REFERENCE_COORDINATES)})"
    lidar_sd = tables.keyframes.get((sample["token"], LIDAR))
    if lidar_sd is None:
        return None, f"sample {sample['token']}: no {LIDAR} keyframe"
    cams = []
    for camera in opt.cameras:
        cam_sd = tables.keyframes.get((sample["token"], camera))
        if cam_sd is None:
            return None, f"sample {sample['token']}: no {camera} keyframe"
        cams.append(cam_sd)
    pose = tables.ego_pose.get(lidar_sd["ego_pose_token"])
    if pose is None:
        return None, f"ego_pose {lidar_sd['ego_pose_token']!r} of sample_data {lidar_sd['token']!r} missing"
    cs = tables.calibrated_sensor[lidar_sd["calibrated_sensor_token"]]  # its channel was read through it
    try:
        mounting = transform_matrix(cs["translation"], cs["rotation"])
    except (KeyError, ValueError) as e:
        return None, f"calibrated_sensor {cs['token']!r} of {LIDAR}: {e}"
    sweeps = None
    if opt.sweeps is not None:
        try:
            sweeps = _sweeps_recipe(tables, lidar_sd, opt.lidar_sweeps, opt.lidar_min_distance)
        except ValueError as e:
            return None, f"{LIDAR} sweeps of sample {sample['token']}: {e}"
    if opt.check_files:
        reason = next((r for r in (missing_file(root, sd["filename"], cam) for sd, cam in zip(cams, opt.cameras))
                       if r), None) or missing_file(root, lidar_sd["filename"], LIDAR)
        if reason is None and sweeps is not None:
            reason = next((r for r in (missing_file(root, f, f"{LIDAR} sweep") for f in sweeps.files[1:]) if r),
                          None)
        if reason:
            return None, reason
    x, y, z = (float(v) for v in pose["translation"])
    try:
        yaw = yaw_of_quaternion(pose["rotation"])
    except ValueError as e:
        return None, f"ego_pose {pose['token']!r}: {e}"
    finite = math.isfinite(x) and math.isfinite(y)
    lat, lon = LATLON[opt.positions](location, x, y) if finite else (math.nan, math.nan)
    if opt.positions == "official":
        yaw -= math.radians(OFFICIAL_ROTATION_DEG.get(location, 0.0))
    image, lidar = cams[0]["filename"], lidar_sd["filename"]
    if opt.panorama is not None:
        image = opt.panorama.relpath(seq, index)
        opt.panorama.recipes[(seq, index)] = PanoramaRecipe(
            tuple(sd["filename"] for sd in cams), tuple(int(sd.get("height") or 0) for sd in cams),
            opt.panorama.params["height_px"], opt.panorama.params["format"])
    if sweeps is not None:
        lidar = opt.sweeps.relpath(seq, index)
        opt.sweeps.recipes[(seq, index)] = sweeps
    opt.mountings[(seq, index)] = mounting
    return RawFrame(seq, index, sample["timestamp"] / 1e6, lat, lon, z, yaw, image, lidar,
                    f"ego_pose {pose['token']}"), None


def _names(value, what: str) -> list[str]:
    """A list option given as a list/tuple or as one comma-separated string."""
    items = value.split(",") if isinstance(value, str) else list(value)
    items = [str(v).strip() for v in items if str(v).strip()]
    if not items:
        raise ValueError(f"{what}: no value given")
    return items


def _splits(versions: dict[str, list[str]]) -> dict[str, SequenceSplit]:
    """The devkit's scene splits for the scenes read, by version (see the module docstring)."""
    s = nuscenes_splits
    train_val, official = {}, {}
    for version, names in versions.items():
        mini = version == "v1.0-mini"
        tr, va = (set(s.MINI_TRAIN), set(s.MINI_VAL)) if mini else (set(s.TRAIN), set(s.VAL))
        for name in names:
            if name in tr or name in va:
                train_val[name] = "train" if name in tr else "test"
            if name in s.TRAIN or name in s.VAL or name in s.TEST:
                official[name] = "test" if name in s.TEST else "train"
    dk = f"nuScenes devkit {s.DEVKIT_VERSION} utils/splits.py"
    return {
        "official": SequenceSplit("official", "the AGPlace paper's official nuScenes split, as its code builds it: "
                                  f"every v1.0-trainval scene (train + val) train, every v1.0-test scene test ({dk})",
                                  official),
        "train-val": SequenceSplit("train-val", "the devkit's scene split of v1.0-trainval: its 700 train scenes "
                                   f"train, its 150 val scenes test (v1.0-mini: mini_train / mini_val) ({dk})",
                                   train_val),
    }


def read(root: Path, sequences: list[str] | None = None, *, version: str = "v1.0-trainval",
         camera: str = "CAM_FRONT", panorama_height: int = 192, panorama_cameras: str = ",".join(PANORAMA_CAMERAS),
         panorama_format: str = "jpg", lidar_sweeps: int = 1, lidar_min_distance: float = 1.0,
         locations: str = "", positions: str = "devkit", check_files: bool = True) -> ReadResult:
    """Read nuScenes keyframes from ``<root>/<version>/*.json`` (``version``: one folder, or several
    comma-separated, e.g. ``v1.0-trainval,v1.0-test``; their scene names must differ).

    seq = scene name, frame = index of the sample in its scene, timestamp = sample time in seconds, alt =
    ego z (metres, map frame); image = the ``camera`` keyframe file, or with ``camera=panorama`` the frame's
    panorama of ``panorama_cameras`` at ``panorama_height`` px (``panorama_format`` jpg, quality 95, or
    png), which the build writes; lidar = the LIDAR_TOP keyframe ``.pcd.bin`` (float32 x 5), or with
    ``lidar_sweeps`` > 1 the build's accumulation of that many scans (see the module docstring). A sample of
    an unknown location, without the keyframes it needs, or (``check_files``) whose files are missing is
    skipped with the reason. ``locations``: only the scenes of these maps (comma-separated; default all).
    ``positions``: ``devkit``, ``wgs84`` or ``official`` (how map metres become lat/lon; module docstring).
    """
    if positions not in POSITIONS:
        raise ValueError(f"positions must be one of {', '.join(POSITIONS)}, got {positions!r}")
    versions = _names(version, "version")
    wanted = set(_names(locations, "locations")) if locations else None
    if wanted and not wanted <= set(REFERENCE_COORDINATES):
        raise ValueError(f"locations: unknown {', '.join(sorted(wanted - set(REFERENCE_COORDINATES)))}; "
                         f"known: {', '.join(REFERENCE_COORDINATES)}")
    if camera == PANORAMA:
        cameras = tuple(_names(panorama_cameras, "panorama_cameras"))
        bad = [c for c in cameras if c not in CAMERAS]
        if bad or len(set(cameras)) != len(cameras):
            raise ValueError(f"panorama_cameras must be distinct names of {', '.join(CAMERAS)}, "
                             f"got {panorama_cameras!r}")
        if not isinstance(panorama_height, int) or isinstance(panorama_height, bool) or panorama_height < 1:
            raise ValueError(f"panorama_height must be a positive number of pixels, got {panorama_height!r}")
        if panorama_format not in PANORAMA_FORMATS:
            raise ValueError(f"panorama_format must be one of {', '.join(PANORAMA_FORMATS)}, got {panorama_format!r}")
        panorama = DerivedFiles("image", PANORAMA, PANORAMA_FORMATS[panorama_format],
                                {"kind": "nuscenes-panorama", "cameras": list(cameras), "height_px": panorama_height,
                                 "format": panorama_format}, {}, make_panorama)
    elif camera in CAMERAS:
        cameras, panorama = (camera,), None
    else:
        raise ValueError(f"camera must be one of {', '.join(CAMERAS)} or {PANORAMA}, got {camera!r}")
    if not isinstance(lidar_sweeps, int) or isinstance(lidar_sweeps, bool) or lidar_sweeps < 1:
        raise ValueError(f"lidar_sweeps must be an integer >= 1 (1: the keyframe alone), got {lidar_sweeps!r}")
    if not (isinstance(lidar_min_distance, (int, float)) and 0 <= lidar_min_distance < math.inf):
        raise ValueError(f"lidar_min_distance must be a distance in metres >= 0, got {lidar_min_distance!r}")
    sweeps = None
    if lidar_sweeps > 1:
        sweeps = DerivedFiles("lidar", f"lidar_top_sweeps{lidar_sweeps}", ".pcd.bin",
                              {"kind": "nuscenes-lidar-sweeps", "sweeps": lidar_sweeps,
                               "min_distance_m": float(lidar_min_distance),
                               "values": ["x", "y", "z", "intensity", "time_lag_s"]}, {}, make_sweeps)
    opt = _Options(cameras, positions, panorama, sweeps, lidar_sweeps, float(lidar_min_distance), check_files)
    root = Path(root)
    tables = [_Tables(root, v) for v in versions]
    scenes: dict[str, tuple[_Tables, dict]] = {}
    for t in tables:
        for s in t.scene.values():
            if wanted is not None and _field(t.log, s["log_token"], "location", "log") not in wanted:
                continue
            if s["name"] in scenes:
                raise ValueError(f"{root}: scene {s['name']} is in both {scenes[s['name']][0].version} and "
                                 f"{t.version}")
            scenes[s["name"]] = (t, s)
    where = root / versions[0] if len(versions) == 1 else root
    names = pick_sequences(list(scenes), sequences, where, "nuScenes scene")
    raws: list[RawFrame] = []
    skipped: list[SkippedFrame] = []
    by_version: dict[str, list[str]] = {}
    for name in names:
        t, scene = scenes[name]
        by_version.setdefault(t.version, []).append(name)
        location = _field(t.log, scene["log_token"], "location", "log")
        first = None  # the scene's LiDAR mounting: that of its first keyframe read
        for index, sample in enumerate(t.samples_of(scene)):
            raw, reason = _frame(t, root, name, index, sample, location, opt)
            if raw is not None:
                mounting = opt.mountings[(name, index)]
                first = mounting if first is None else first
                if np.abs(mounting - first).max() > MOUNTING_TOLERANCE:
                    raw, reason = None, (f"sample {sample['token']}: its {LIDAR} calibration differs from the one "
                                         f"of the scene's first keyframe (one mounting per scene is recorded)")
            if raw is None:
                skipped.append(SkippedFrame(name, index, reason))
            else:
                raws.append(raw)
    result = finish(raws, skipped)
    kept = {(f.seq, f.frame) for f in result.frames}
    for f in result.frames:
        result.lidar_to_vehicle.setdefault(f.seq, opt.mountings[(f.seq, f.frame)].tolist())
    for d in (panorama, sweeps):
        if d is not None:
            d.recipes = {k: v for k, v in d.recipes.items() if k in kept}
            result.derived[d.column] = d
    result.splits = _splits(by_version)
    return result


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
    "PANORAMA_CAMERAS",
    "REFERENCE_COORDINATES",
    "derive_latlon",
    "derive_latlon_official",
    "derive_latlon_wgs84",
    "get_coordinate",
    "keyframe_files",
    "make_panorama",
    "make_sweeps",
    "read",
    "read_camera",
    "transform_matrix",
    "yaw_of_quaternion",
]
