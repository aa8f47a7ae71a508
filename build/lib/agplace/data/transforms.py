"""Sample transforms: query image resize + normalise, aerial tile centre crop + normalise, LiDAR
filtering (range, optional ground removal with open3d's RANSAC plane, optional north-up rotation and
square crop to the tile's footprint)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """[H, W, 3] uint8 RGB -> [3, H, W] float32, ImageNet-normalised."""
    x = (img.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


@dataclass(frozen=True)
class ImageTransform:
    """Resize so the short side is ``short_side`` (AGPlace: 256), keep the aspect ratio."""

    short_side: int = 256

    bird_eye = False
    """The camera's own perspective view (see :class:`agplace.data.ground_plane.GroundPlaneTransform`)."""

    def __call__(self, img: np.ndarray, yaw: float | None = None) -> torch.Tensor:
        """img [H, W, 3] uint8 -> [3, h, w]; ``yaw`` (the frame's heading) is not needed for this view."""
        h, w = img.shape[:2]
        s = self.short_side / min(h, w)
        size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
        if size != (w, h):
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        return to_tensor(img)


@dataclass(frozen=True)
class TileTransform:
    """Crop ``crop`` pixels around the tile's centre (AGPlace: 256 of 320), optionally resize to ``resize``.

    ``shift`` moves the crop's centre by (right, down) tile pixels: the tile as a database would hold it
    for a place that far from the tile's centre (a grid tile off the query's position), for training
    positives that are not centred on the query and for the recall-against-offset curve."""

    crop: int = 256
    resize: int | None = None

    @property
    def scale(self) -> int:
        """Tile pixels per output pixel when it is a whole number (256 -> 64: 4), else 1 (no wide windows)."""
        out = self.resize or self.crop
        return self.crop // out if self.crop % out == 0 else 1

    def __call__(self, img: np.ndarray, shift: tuple[int, int] = (0, 0)) -> torch.Tensor:
        """img [H, W, 3] uint8 -> [3, out, out]; ``shift`` (right, down) tile pixels off the centre."""
        h, w = img.shape[:2]
        if self.crop > min(h, w):
            raise ValueError(f"tile {w}x{h} is smaller than the crop {self.crop}")
        y0, x0 = (h - self.crop) // 2 + int(shift[1]), (w - self.crop) // 2 + int(shift[0])
        if not (0 <= y0 <= h - self.crop and 0 <= x0 <= w - self.crop):
            raise ValueError(f"tile {w}x{h}: a {self.crop} px crop shifted by {tuple(shift)} px leaves the tile")
        img = img[y0:y0 + self.crop, x0:x0 + self.crop]
        if self.resize and self.resize != self.crop:
            img = cv2.resize(img, (self.resize, self.resize), interpolation=cv2.INTER_AREA)
        return to_tensor(img)

    def widened(self, margin: int) -> TileTransform:
        """The transform of a window ``margin`` output pixels wider on every side, at the same scale: its
        output [3, out + 2 margin, out + 2 margin] holds, at every whole-pixel offset within the margin, the
        output this transform gives for a tile shifted by ``scale`` x that offset (the same pixels: the
        resize is a box average over ``scale`` x ``scale`` blocks that line up, see :func:`window`)."""
        f = self.scale
        return TileTransform(self.crop + 2 * f * margin, (self.resize or self.crop) + 2 * margin)


def window(wide: torch.Tensor, margin: int, dx: int, dy: int) -> torch.Tensor:
    """The [C, out, out] window of a widened tile [C, out + 2 margin, ...] whose centre is (dx right, dy
    down) output pixels off the middle; |dx|, |dy| <= margin."""
    if max(abs(dx), abs(dy)) > margin:
        raise ValueError(f"window offset ({dx}, {dy}) exceeds the margin {margin}")
    out = wide.shape[-1] - 2 * margin
    return wide[..., margin + dy:margin + dy + out, margin + dx:margin + dx + out]


_DENSE_CELLS = 1 << 21
"""grid_mean counts into a dense array over the cloud's bounding grid up to this many cells (16 MiB of
float64 sums); a larger grid has its keys sorted instead."""


def grid_mean(pts: np.ndarray, cell: float) -> np.ndarray:
    """[N, D] points -> [M, D] float32, one row per occupied ``cell``-metre grid cell (x, y, z): the mean of
    its points, every column averaged; rows in ascending cell order."""
    if not cell > 0:
        raise ValueError(f"grid cell must be positive, got {cell}")
    q = np.floor(pts[:, :3].astype(np.float64) / cell).astype(np.int64)
    q -= q.min(axis=0)
    span = q.max(axis=0) + 1
    keys = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]  # x-major, like the voxel keys
    cells = int(np.prod(span))
    if cells <= _DENSE_CELLS:
        # a bounded grid (e.g. a cloud cropped to a tile): count into every cell and keep the occupied ones,
        # ascending, instead of sorting the keys; the sums still run in point order, so the means are bit
        # for bit those of the sorted path
        full = np.bincount(keys, minlength=cells)
        occupied = np.flatnonzero(full)
        counts = full[occupied]

        def column_sums(w: np.ndarray) -> np.ndarray:
            return np.bincount(keys, weights=w, minlength=cells)[occupied]
    else:
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)

        def column_sums(w: np.ndarray) -> np.ndarray:
            return np.bincount(inverse, weights=w, minlength=len(counts))
    out = np.empty((len(counts), pts.shape[1]), np.float32)
    for c in range(pts.shape[1]):
        out[:, c] = column_sums(pts[:, c].astype(np.float64)) / counts
    return out


@dataclass(frozen=True)
class PointTransform:
    """LiDAR filtering and framing: keep points within ``max_range`` metres (horizontal) and above
    ``min_range``; optionally remove the ground plane (open3d ``segment_plane``, RANSAC, inlier distance
    ``ground_threshold`` metres); optionally rotate the cloud north-up and crop it to a square.

    ``to_vehicle`` (a [3, 3] rotation as nested tuples, or None) first turns the sensor's axes into the
    vehicle frame's (x forward, y left, z up; :mod:`agplace.common.vehicle_frame`), as the log's calibration
    gives them (:func:`agplace.data.datamodule.AGDataModule` reads it from a KITTI-360 calibration; a
    frame's own, from its sequence's calibration in meta.json, is passed per call); None keeps the sensor's
    axes, which must then be the vehicle's. The cloud stays centred on the sensor.

    ``north_up`` rotates x, y by the frame's heading (ENU yaw: 0 = east, counter-clockwise), so x points
    east and y north, the axes of a north-up aerial tile: the rotation between the scan and the tile is
    then given, not learned. ``square`` (metres) keeps the points with |x|, |y| <= square, in the north-up
    frame when ``north_up``: the footprint an aerial tile of side 2 x square covers. ``grid`` (metres)
    replaces the points of each grid cell by their mean, in the DataLoader worker: with ``grid`` equal to
    (or a divisor of) the model's voxel size, voxelising the result gives the same voxels with the same
    mean features, from a few thousand points instead of ~100,000 (the mean of a cell's points lies in
    the cell)."""

    max_range: float = 100.0
    min_range: float = 0.0
    remove_ground: bool = False
    ground_threshold: float = 0.2
    north_up: bool = False
    square: float | None = None
    grid: float | None = None
    to_vehicle: tuple | None = None

    def __call__(self, pts: np.ndarray, yaw: float | None = None, to_vehicle: np.ndarray | None = None
                 ) -> torch.Tensor:
        """pts [N, >=3] (x, y, z in the sensor frame, then features) -> float32 [M, same columns].
        ``to_vehicle`` [3, 3]: this frame's own LiDAR axes (its sequence's calibration), in place of the
        transform's ``to_vehicle``."""
        rotation = self.to_vehicle if to_vehicle is None else to_vehicle
        if rotation is not None:
            pts = np.array(pts, dtype=np.float32, copy=True)
            pts[:, :3] = pts[:, :3].astype(np.float64) @ np.asarray(rotation, np.float64).T
        r = np.hypot(pts[:, 0], pts[:, 1])
        pts = pts[(r <= self.max_range) & (r >= self.min_range)]
        if self.remove_ground and len(pts) >= 3:
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[:, :3].astype(np.float64)))
            o3d.utility.random.seed(0)  # RANSAC: the same cloud always loses the same points
            _, inliers = pcd.segment_plane(self.ground_threshold, 3, 100)
            keep = np.ones(len(pts), bool)
            keep[np.asarray(inliers, dtype=np.int64)] = False
            pts = pts[keep]
        if self.north_up:
            if yaw is None or not np.isfinite(yaw):
                raise ValueError(f"north_up needs the frame's heading, got yaw={yaw}")
            c, s = np.cos(yaw), np.sin(yaw)
            pts = np.array(pts, dtype=np.float32, copy=True)
            x, y = pts[:, 0].copy(), pts[:, 1]
            pts[:, 0] = c * x - s * y
            pts[:, 1] = s * x + c * y
        if self.square is not None:
            pts = pts[(np.abs(pts[:, 0]) <= self.square) & (np.abs(pts[:, 1]) <= self.square)]
        if self.grid is not None and len(pts):
            pts = grid_mean(pts, self.grid)
        return torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32))
