"""Appearance: world-space texture noise, facade windows, Lambertian sun light with ray-cast shadows, sky.

Texture is a function of the world position only, so the camera and the aerial tiles see the same
asphalt stains and roof patterns.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .materials import MATERIAL_ID, NOISE_AMP, NOISE_FREQ, REFLECTANCE
from .mesh import Scene
from .world import CURB_HEIGHT, FLOOR_HEIGHT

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


_LATTICE = 128  # period of the noise lattice, in lattice units


@lru_cache(maxsize=4)
def _lattice(seed: int) -> np.ndarray:
    """Random values on a periodic 128^3 lattice (flattened float32), one per seed."""
    return np.random.default_rng([seed, 99]).random(_LATTICE**3, dtype=np.float32)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at points [N, 3] (lattice spacing 1, period 128), float32."""
    lat = _lattice(seed)
    f = np.floor(p)
    i = f.astype(np.int64) & (_LATTICE - 1)
    w = (p - f).astype(np.float32)
    w = w * w * (3 - 2 * w)
    j = (i + 1) & (_LATTICE - 1)
    ix = [i[:, 0] * _LATTICE * _LATTICE, j[:, 0] * _LATTICE * _LATTICE]
    iy = [i[:, 1] * _LATTICE, j[:, 1] * _LATTICE]
    iz = [i[:, 2], j[:, 2]]
    wx = [1 - w[:, 0], w[:, 0]]
    wy = [1 - w[:, 1], w[:, 1]]
    wz = [1 - w[:, 2], w[:, 2]]
    out = np.zeros(len(p), np.float32)
    for a in (0, 1):
        for b in (0, 1):
            base = ix[a] + iy[b]
            wab = wx[a] * wy[b]
            out += wab * (wz[0] * lat[base + iz[0]] + wz[1] * lat[base + iz[1]])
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
