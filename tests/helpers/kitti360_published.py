"""KITTI-360's published calibration, as numbers: the files of its ``calibration/`` folder that the pose-frame
consumers read (``calib_cam_to_pose.txt``, ``calib_cam_to_velo.txt``, the rectified entries of
``perspective.txt``), written in KITTI-360's own layout.

The values are those of the dataset's calibration release (the same numbers appear in many public
KITTI-360 loaders). What they say about frames, checked by tests/test_kitti360_frames.py: image_00's right
axis is the pose's +y and its down axis the pose's +z, the camera sits 0.65 m above the IMU at a negative z
(the pose frame is x forward, y right, z down, as the devkit's ``postprocessPoses`` makes it), and the
Velodyne is x forward, y left, z up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CAM_TO_POSE = {
    "image_00": [0.0371783278, -0.0986182135, 0.9944306009, 1.5752681039, 0.9992675562, -0.0053553387,
                 -0.0378902567, 0.0043914093, 0.0090621821, 0.9951109327, 0.0983468786, -0.6500000000],
    "image_01": [0.0194000864, -0.1051529641, 0.9942668106, 1.5977241400, 0.9997374956, -0.0100836652,
                 -0.0205732716, 0.5981494900, 0.0121891942, 0.9944049345, 0.1049297370, -0.6488433108],
    "image_02": [0.9995185086, 0.0041276589, -0.0307524527, 0.7264036936, -0.0307926666, 0.0100608424,
                 -0.9994751579, -0.1499658517, -0.0038160970, 0.9999408692, 0.0101830998, -1.0686400091],
    "image_03": [-0.9996821702, 0.0005703407, -0.0252038325, 0.7016842127, -0.0252033830, 0.0007820814,
                 0.9996820384, 0.7463650950, 0.0005898709, 0.9999995315, -0.0007674583, -1.0751978255],
}
CAM_TO_VELO = [0.04307104361, -0.08829286498, 0.995162929, 0.8043914418, -0.999004371, 0.007784614041,
               0.04392796942, 0.2993489574, -0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824]
PERSPECTIVE = {
    "S_rect_00": [1408.0, 376.0],
    "R_rect_00": [0.999974, -0.007141, -0.000089, 0.007141, 0.999969, -0.003247, 0.000112, 0.003247, 0.999995],
    "P_rect_00": [552.554261, 0.0, 682.049453, 0.0, 0.0, 552.554261, 238.769549, 0.0, 0.0, 0.0, 1.0, 0.0],
    "S_rect_01": [1408.0, 376.0],
    "R_rect_01": [0.999778, -0.012115, 0.017222, 0.012059, 0.999922, 0.003351, -0.017261, -0.003143, 0.999846],
    "P_rect_01": [552.554261, 0.0, 682.049453, -328.318735, 0.0, 552.554261, 238.769549, 0.0, 0.0, 0.0, 1.0, 0.0],
}
IMAGE_SIZE = (1408, 376)
VEHICLE_FROM_POSE = np.diag([1.0, -1.0, -1.0, 1.0])
"""What the published numbers say: the pose frame is x forward, y right, z down (a half turn about x from
the vehicle frame x forward, y left, z up)."""


def matrix(values: list[float]) -> np.ndarray:
    """12 row-major values -> [4, 4]."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(values, float).reshape(3, 4)
    return m


def write_published_calibration(root: Path) -> Path:
    """``root/calibration/`` with KITTI-360's published calibration files; returns ``root``."""
    cal = Path(root) / "calibration"
    cal.mkdir(parents=True, exist_ok=True)
    (cal / "calib_cam_to_pose.txt").write_text(
        "".join(f"{k}: " + " ".join(f"{v:.10f}" for v in vals) + "\n" for k, vals in CAM_TO_POSE.items()))
    (cal / "calib_cam_to_velo.txt").write_text(" ".join(f"{v:.10g}" for v in CAM_TO_VELO) + "\n")
    lines = ["calib_time: 09-Jan-2012 14:00:00", "corner_dist: 9.950000e-02"]
    lines += [f"{k}: " + " ".join(f"{v:.6e}" for v in vals) for k, vals in PERSPECTIVE.items()]
    (cal / "perspective.txt").write_text("\n".join(lines) + "\n")
    return Path(root)
