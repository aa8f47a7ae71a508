"""The vehicle's sensor rig (KITTI-360's) and the camera and LiDAR renderers.

Frames, as KITTI-360 has them (docs/architecture.md, "Frames"): the pose/IMU frame that ``poses.txt``
maps to the world is x forward, y right, z down; the cameras are x right, y down, z forward; the
Velodyne is x forward, y left, z up. The renderers work in the vehicle frame (x forward, y left, z up,
origin at the pose origin; :mod:`agplace.common.vehicle_frame`), the files get the pose frame through
:data:`POSE_FROM_VEHICLE`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .materials import MATERIAL_ID
from .mesh import Scene
from .shading import Lighting, lidar_reflectance, row_dot, rows_matmul, shade, sky

POSE_FROM_VEHICLE = np.diag([1.0, -1.0, -1.0, 1.0])
"""Vehicle frame (forward, left, up) -> KITTI-360's pose frame (forward, right, down): a half turn about x,
its own inverse."""

# camera axes (right, down, forward) expressed in the vehicle frame (forward, left, up), per camera
_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_LEFT = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # looks left, right axis backwards
_RIGHT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])  # looks right, right axis forwards


def _rigid(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


@dataclass(frozen=True)
class Rig:
    """Mounting of the sensors (vehicle frame: forward, left, up, metres from the pose origin), and the
    camera intrinsics for an image of ``image_size`` (w, h).

    KITTI-360's rig: the perspective stereo pair image_00 / image_01 (image_01 ``stereo_baseline`` to the
    right; synthtown renders image_00 only), the side-looking fisheyes image_02 (left) and image_03 (right),
    mounted higher and further back (their mountings are written to the calibration; they are not
    rendered), and the Velodyne between them."""

    image_size: tuple[int, int]
    imu_height: float = 0.95  # pose origin above the road
    cam_in_vehicle: tuple[float, float, float] = (1.57, 0.0, 0.70)
    velo_in_vehicle: tuple[float, float, float] = (0.77, 0.0, 0.85)
    stereo_baseline: float = 0.594  # KITTI-360's: P_rect_01's -fx * b over fx
    fisheye_in_vehicle: tuple[float, float, float] = (0.72, 0.45, 1.07)  # image_02; image_03 at -y
    focal_ratio: float = 552.554 / 1408.0  # KITTI-360's rectified fx over its image width
    velo_fov_deg: tuple[float, float] = field(default=(2.0, -24.9))  # HDL-64E: +2 to -24.9 degrees

    @property
    def cam_to_vehicle(self) -> np.ndarray:
        """image_00 -> vehicle frame [4, 4]."""
        return _rigid(_FORWARD, self.cam_in_vehicle)

    @property
    def velo_to_vehicle(self) -> np.ndarray:
        return _rigid(np.eye(3), self.velo_in_vehicle)

    def cameras_to_vehicle(self) -> dict[str, np.ndarray]:
        """image_00 ... image_03 -> vehicle frame [4, 4] each (KITTI-360's four cameras)."""
        f, lf, u = self.cam_in_vehicle
        ff, fl, fu = self.fisheye_in_vehicle
        return {"image_00": self.cam_to_vehicle, "image_01": _rigid(_FORWARD, (f, lf - self.stereo_baseline, u)),
                "image_02": _rigid(_LEFT, (ff, fl, fu)), "image_03": _rigid(_RIGHT, (ff, -fl, fu))}

    @property
    def cam_to_pose(self) -> np.ndarray:
        """image_00 -> pose frame [4, 4] (what ``calib_cam_to_pose.txt`` holds)."""
        return POSE_FROM_VEHICLE @ self.cam_to_vehicle

    @property
    def velo_to_pose(self) -> np.ndarray:
        return POSE_FROM_VEHICLE @ self.velo_to_vehicle

    @property
    def cam_to_velo(self) -> np.ndarray:
        return np.linalg.inv(self.velo_to_vehicle) @ self.cam_to_vehicle

    @property
    def K(self) -> np.ndarray:
        w, h = self.image_size
        f = self.focal_ratio * w
        return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


@lru_cache(maxsize=8)
def _camera_rays(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the camera frame [h*w, 3] and the vignetting factor [h*w] (cached)."""
    w, h = rig.image_size
    k = rig.K
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(u.shape)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r2 = (((u - k[0, 2]) / w) ** 2 + ((v - k[1, 2]) / w) ** 2).reshape(-1)
    return d, 1.0 - 0.25 * r2


def render_camera(scene: Scene, cam_to_world: np.ndarray, rig: Rig, light: Lighting, seed: int,
                  rng: np.random.Generator) -> np.ndarray:
    """A pinhole image [h, w, 3] uint8 of the scene from a camera pose (4x4, camera -> world).

    Hits and misses are gathered once through index arrays and the image is finished in place: the same
    float operations on the same values as masking each array in turn, with fewer copies.
    """
    w, h = rig.image_size
    d_cam, vignette = _camera_rays(rig)
    dirs = rows_matmul(d_cam, cam_to_world[:3, :3].T)
    origin = cam_to_world[:3, 3]
    hit = scene.cast(np.broadcast_to(origin, dirs.shape), dirs)
    ok = hit["prim"] >= 0
    hits, misses = np.flatnonzero(ok), np.flatnonzero(~ok)
    img = np.empty((len(dirs), 3))
    img[misses] = sky(np.take(dirs, misses, axis=0), light)
    d_hit = np.take(dirs, hits, axis=0)
    pts = d_hit * hit["t"][hits].astype(np.float64)[:, None]  # the float32 t widened once, exactly
    pts += origin
    img[hits] = shade(scene, pts, np.take(hit["normal"], hits, axis=0), d_hit, hit["prim"][hits], light, seed)
    img *= vignette[:, None]
    img += rng.normal(0.0, 0.012, img.shape)
    np.clip(img, 0, 1, out=img)
    img *= 255
    return np.round(img, out=img).astype(np.uint8).reshape(h, w, 3)


@lru_cache(maxsize=8)
def _lidar_rays(fov_deg: tuple[float, float], beams: int, columns: int) -> np.ndarray:
    """Unit beam directions [beams * columns, 3] in the Velodyne frame, beam-major (cached, read-only)."""
    el = np.radians(np.linspace(fov_deg[0], fov_deg[1], beams))
    az = np.arange(columns) * (2 * np.pi / columns)
    ee, aa = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)
    d.flags.writeable = False
    return d


def scan_lidar(scene: Scene, velo_to_world: np.ndarray, rig: Rig, beams: int, columns: int, max_range: float,
               rng: np.random.Generator) -> np.ndarray:
    """A 360-degree scan [N, 4] float32 (x, y, z, reflectance) in the Velodyne frame.

    Range noise 2 cm; dropouts that grow at grazing incidence and on glass; no return past ``max_range``.
    The beam directions are cached per rig and the kept returns gathered once by index; the dropout test
    is computed for the valid returns only (the others are never kept); the float64 columns are cast into
    the float32 output as ``astype`` would.
    """
    d_sensor = _lidar_rays(tuple(rig.velo_fov_deg), beams, columns)
    dirs = rows_matmul(d_sensor, velo_to_world[:3, :3].T)
    hit = scene.cast(np.broadcast_to(velo_to_world[:3, 3], dirs.shape), dirs)
    t = hit["t"]
    valid = np.flatnonzero((hit["prim"] >= 0) & (t < max_range) & (t > 1.0))
    mat = scene.mesh.material[hit["prim"][valid]]
    cos = np.abs(row_dot(np.take(hit["normal"], valid, axis=0), np.take(dirs, valid, axis=0)))
    p_drop = 0.03 + 0.25 * (1 - cos) ** 3 + 0.6 * (mat == MATERIAL_ID["car_glass"])
    kept = rng.random(len(t))[valid] >= p_drop  # one draw per beam, returned or not, as always
    keep = valid[kept]
    mat, cos = mat[kept], cos[kept]
    rng_noisy = t[keep] + rng.normal(0.0, 0.02, len(keep))
    refl = lidar_reflectance(mat) * (0.55 + 0.45 * cos) * (1 + rng.normal(0.0, 0.05, len(keep)))
    out = np.empty((len(keep), 4), np.float32)
    out[:, :3] = np.take(d_sensor, keep, axis=0) * rng_noisy[:, None]
    out[:, 3] = np.clip(refl, 0.0, 1.0)
    return out
