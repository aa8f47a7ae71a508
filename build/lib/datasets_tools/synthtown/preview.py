"""A preview per sequence: camera image, LiDAR bird's-eye view, satellite and road-map crops side by side."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from ..tiles import crop_centered, local_tile_reader, metres_per_pixel

PANEL = 256


def lidar_bev(points_world_rel: np.ndarray, metres_per_px: float, size: int = PANEL) -> np.ndarray:
    """North-up bird's-eye view [size, size, 3] of points [N, >=3] (east, north, up relative to the
    sensor's ground point), coloured by height."""
    img = np.full((size, size, 3), 20, np.uint8)
    col = np.floor(points_world_rel[:, 0] / metres_per_px + size / 2).astype(int)
    row = np.floor(-points_world_rel[:, 1] / metres_per_px + size / 2).astype(int)
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    h = np.clip((points_world_rel[ok, 2] + 1.5) / 12.0, 0, 1)  # road level already clearly visible
    colours = cv2.applyColorMap((h * 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    order = np.argsort(points_world_rel[ok, 2])  # higher points drawn last
    img[row[ok][order], col[ok][order]] = colours[order]
    return img


def _arrow(img: np.ndarray, yaw: float, colour=(255, 40, 40)) -> None:
    c = np.array([img.shape[1] / 2, img.shape[0] / 2])
    tip = c + 18 * np.array([math.cos(yaw), -math.sin(yaw)])
    cv2.arrowedLine(img, tuple(int(v) for v in c), tuple(int(v) for v in tip), colour, 2, tipLength=0.4)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], 0)


def make_preview(camera: np.ndarray, points_world_rel: np.ndarray, lat: float, lon: float, yaw: float,
                 tiles_root: Path, zoom: int, title: str) -> np.ndarray:
    """Compose the preview [H, 768, 3] uint8 (RGB). The BEV and both crops share one scale, north up."""
    mpp = metres_per_pixel(lat, zoom)
    panels = [_label(lidar_bev(points_world_rel, mpp), f"LiDAR BEV ({PANEL * mpp:.0f} m)")]
    for style in ("satellite", "roadmap"):
        crop = crop_centered(lat, lon, zoom, PANEL, local_tile_reader(tiles_root / style))
        panels.append(_label(crop.copy(), f"{style} z{zoom}"))
    for p in panels:
        _arrow(p[22:], yaw)
    width = PANEL * 3
    cam = cv2.resize(camera, (width, int(round(camera.shape[0] * width / camera.shape[1]))),
                     interpolation=cv2.INTER_AREA)
    return np.concatenate([_label(cam, title), np.concatenate(panels, 1)], 0)
