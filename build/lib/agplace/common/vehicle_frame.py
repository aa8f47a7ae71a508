"""The vehicle frame every consumer works in, derived from a log's calibration, never assumed.

Datasets disagree on their pose frame's axes: KITTI-360's ``poses.txt`` maps an IMU frame of x forward,
y right, z down (its ``calib_cam_to_pose.txt`` puts image_00's right axis on the pose's +y, its down axis on
+z, the camera above the IMU at a negative z; docs/architecture.md, "Frames"), while nuScenes' ego frame
is x forward, y left, z up. The code that rasterises the road plane, bands LiDAR points by height or turns
a cloud north-up works in one frame, the **vehicle frame**: x forward, y left, z up, origin at the pose
origin (the GNSS position a tile is centred on).

The turn from a pose frame to the vehicle frame is read from the camera calibration: a pinhole camera's
axes are fixed by its projection (x right, y down, z along the optical axis; the image rows grow down),
so a forward-looking camera's mounting in the pose frame says which pose axis points up. Forward is the
pose's +x, the axis whose heading is the frame's yaw (OXTS yaw and ``poses.txt``'s heading are those of
+x); a forward camera that looks along another axis is an error, not a guess.
"""

from __future__ import annotations

import numpy as np

AXIS_NAMES = ("+x", "+y", "+z", "-x", "-y", "-z")
MAX_TILT_DEG = 30.0
"""A camera's down axis (or optical axis) farther than this from the nearest pose axis is refused: the
snap to a pose axis would be a guess."""


def _nearest_axis(v: np.ndarray, what: str) -> np.ndarray:
    """The signed unit pose axis nearest the unit vector ``v`` [3]; ValueError past MAX_TILT_DEG."""
    v = np.asarray(v, float)
    k = int(np.argmax(np.abs(v)))
    axis = np.zeros(3)
    axis[k] = np.sign(v[k])
    angle = np.degrees(np.arccos(np.clip(abs(v[k]) / np.linalg.norm(v), -1.0, 1.0)))
    if angle > MAX_TILT_DEG:
        raise ValueError(f"{what} is {angle:.1f} degrees from the nearest pose axis "
                         f"({AXIS_NAMES[k + 3 * (v[k] < 0)]}); the pose frame's axes cannot be read from it")
    return axis


def vehicle_from_pose(cam_to_pose: np.ndarray) -> np.ndarray:
    """[4, 4] signed permutation: pose-frame point -> vehicle-frame point (x forward, y left, z up).

    ``cam_to_pose`` [4, 4]: a forward-looking camera's mounting (camera x right, y down, z forward -> pose
    frame). Up is the pose axis nearest the camera's -y, forward the pose +x; the camera must look along
    +x (within MAX_TILT_DEG), else ValueError. Identity for a pose frame that already is the vehicle
    frame; diag(1, -1, -1, 1) for KITTI-360's x forward, y right, z down."""
    r = np.asarray(cam_to_pose, float)[:3, :3]
    up = _nearest_axis(-r[:, 1], "the camera's up axis (-y)")
    ahead = _nearest_axis(r[:, 2], "the camera's optical axis (+z)")
    forward = np.array([1.0, 0.0, 0.0])
    if not np.array_equal(ahead, forward):
        k = int(np.argmax(np.abs(ahead)))
        raise ValueError(f"the camera looks along the pose's {AXIS_NAMES[k + 3 * (ahead[k] < 0)]} axis, not +x "
                         "(forward, whose heading is the frame's yaw); give a forward-looking camera")
    left = np.cross(up, forward)
    out = np.eye(4)
    out[:3, :3] = np.stack([forward, left, up])  # rows: the vehicle axes in pose coordinates
    return out


def rotation_or_none(t: np.ndarray, atol: float = 1e-9) -> np.ndarray | None:
    """The rotation [3, 3] of a rigid transform ``t`` [4, 4], or None when it is the identity within
    ``atol`` (a calibration file's print precision): a sensor already aligned with the vehicle frame is
    left as it is, bit for bit."""
    r = np.asarray(t, float)[:3, :3]
    return None if np.allclose(r, np.eye(3), rtol=0.0, atol=atol) else r


def rigid_transform(value, what: str, atol: float = 1e-6) -> np.ndarray:
    """``value`` as a [4, 4] float64 rigid transform (an orthonormal rotation of determinant +1 within
    ``atol``, a finite translation, the last row 0 0 0 1); ValueError naming ``what`` otherwise."""
    try:
        t = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: not a 4 x 4 matrix of numbers") from None
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise ValueError(f"{what}: not a finite 4 x 4 matrix (shape {t.shape})")
    r = t[:3, :3]
    if not (np.allclose(r @ r.T, np.eye(3), rtol=0.0, atol=atol) and np.linalg.det(r) > 0
            and np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=atol)):
        raise ValueError(f"{what}: not a rigid transform (its rotation is not orthonormal with determinant +1, "
                         "or its last row is not 0 0 0 1)")
    return t
