"""Appearance: world-space texture noise, facade windows, Lambertian sun light with ray-cast shadows, sky.

Texture is a function of the world position only, so the camera and the aerial tiles see the same
asphalt stains and roof patterns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .materials import MATERIAL_ID, NOISE_AMP, NOISE_FREQ, REFLECTANCE
from .mesh import Scene
from .world import CURB_HEIGHT, FLOOR_HEIGHT

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


@dataclass(frozen=True)
class Lighting:
    """Sun direction (compass azimuth and elevation, degrees), sun and sky colours, light levels."""

    name: str
    sun_azimuth: float
    sun_elevation: float
    sun_colour: tuple[float, float, float]
    direct: float = 0.85
    ambient: float = 0.38

    @property
    def sun_dir(self) -> np.ndarray:
        """Unit vector towards the sun in (east, north, up)."""
        az, el = np.radians(self.sun_azimuth), np.radians(self.sun_elevation)
        return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])

    def to_dict(self) -> dict:
        return {"name": self.name, "sun_azimuth_deg": self.sun_azimuth, "sun_elevation_deg": self.sun_elevation,
                "sun_colour": list(self.sun_colour), "direct": self.direct, "ambient": self.ambient}


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1) (splitmix-style mixing on uint64)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (
            iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)) ^ (
            iz.astype(np.uint64) * np.uint64(0x165667B19E3779F9)) ^ np.uint64(seed * 0x27D4EB2F165667C5 & 0xFFFFFFFF)
        h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9) & _M64
        h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB) & _M64
        h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at points [N, 3] (lattice spacing 1)."""
    f = np.floor(p)
    i = f.astype(np.int64)
    w = p - f
    w = w * w * (3 - 2 * w)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                wt = (w[:, 0] if dx else 1 - w[:, 0]) * (w[:, 1] if dy else 1 - w[:, 1]) * (
                    w[:, 2] if dz else 1 - w[:, 2])
                out += wt * _hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def texture(points: np.ndarray, material: np.ndarray, seed: int) -> np.ndarray:
    """Multiplicative texture factor [N] from two octaves of noise at each material's frequency."""
    freq = NOISE_FREQ[material][:, None].astype(np.float64)
    n = 0.65 * value_noise(points * freq, seed) + 0.35 * value_noise(points * freq * 4.1, seed + 1)
    return 1.0 + NOISE_AMP[material] * (2.0 * n - 1.0) * 1.6


def albedo(scene: Scene, points: np.ndarray, prim: np.ndarray, seed: int) -> np.ndarray:
    """Base colour x texture at hits [N, 3] of primitives [N] (all valid); facades get windows."""
    mesh = scene.mesh
    mat = mesh.material[prim]
    col = mesh.colour[prim].astype(np.float64) * texture(points, mat, seed)[:, None]
    facade = mat == MATERIAL_ID["facade"]
    if facade.any():
        tan = mesh.tangent[prim[facade]]
        u = points[facade, 0] * tan[:, 0] + points[facade, 1] * tan[:, 1]
        v = points[facade, 2] - CURB_HEIGHT
        window = ((u % 2.6) > 0.7) & ((u % 2.6) < 1.9) & ((v % FLOOR_HEIGHT) > 0.9) & (
            (v % FLOOR_HEIGHT) < 2.3)
        glass = np.array([0.16, 0.20, 0.26]) * (0.8 + 0.4 * value_noise(points[facade] * 0.5, seed + 2))[:, None]
        col[facade] = np.where(window[:, None], glass, col[facade])
    return col


def shade(scene: Scene, points: np.ndarray, normals: np.ndarray, dirs: np.ndarray, prim: np.ndarray,
          light: Lighting, seed: int) -> np.ndarray:
    """Lit colour [N, 3] in [0, 1] of hits: albedo * (ambient + sun * cos * not-in-shadow)."""
    n = normals * np.where((normals * dirs).sum(1) > 0, -1.0, 1.0)[:, None]  # face the viewer
    sun = light.sun_dir
    cos = np.clip(n @ sun, 0.0, None)
    lit = cos > 0
    shadow = np.zeros(len(points), bool)
    if lit.any():
        origins = points[lit] + n[lit] * 0.02
        shadow[lit] = scene.occluded(origins, np.tile(sun, (int(lit.sum()), 1)))
    sky_fill = 0.75 + 0.25 * n[:, 2]  # surfaces facing up see more sky
    light_rgb = light.ambient * sky_fill[:, None] + (light.direct * cos * ~shadow)[:, None] * np.asarray(
        light.sun_colour)
    return np.clip(albedo(scene, points, prim, seed) * light_rgb * 1.15, 0.0, 1.0)


def sky(dirs: np.ndarray, light: Lighting) -> np.ndarray:
    """Sky colour [N, 3]: horizon haze to zenith blue, tinted by the sun, brighter towards it."""
    el = np.clip(dirs[:, 2], 0.0, 1.0)[:, None] ** 0.6
    horizon, zenith = np.array([0.80, 0.85, 0.90]), np.array([0.33, 0.52, 0.82])
    col = horizon * (1 - el) + zenith * el
    glow = np.clip(dirs @ light.sun_dir, 0, 1)[:, None] ** 8 * 0.35
    return np.clip(col * (0.85 + 0.15 * np.asarray(light.sun_colour)) + glow * np.asarray(light.sun_colour), 0, 1)


def lidar_reflectance(material: np.ndarray) -> np.ndarray:
    return REFLECTANCE[material]
