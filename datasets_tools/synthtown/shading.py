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
_ROW_BLOCK = 2048  # rows per BLAS call in rows_matmul


def rows_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for ``a`` [N, 3] and ``b`` [3, 3] or [3], in blocks of rows.

    Why: OpenBLAS hands a product this size (a camera's 132k rays) to a second thread, and on a busy
    machine the caller then waits for that thread to be scheduled: ~40 ms a frame measured on the loaded
    2-core machine, against ~1.5 ms on one thread. A block of 2048 rows stays under OpenBLAS's threading
    thresholds (m * n * k for gemm, m * n for gemv), so it runs on the calling thread; each row's dot
    product is the same kernel's, so the values are the one-call product's (checked bit for bit in
    tests/test_synthtown_exact.py, with whatever BLAS numpy has there).
    """
    out = np.empty((len(a),) + b.shape[1:], np.result_type(a, b))
    for s in range(0, len(a), _ROW_BLOCK):
        np.matmul(a[s:s + _ROW_BLOCK], b, out=out[s:s + _ROW_BLOCK])
    return out


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products [N] of ``a`` [N, 3] and ``b`` [N, 3], in float64.

    ``(a * b).sum(1)`` without its [N, 3] product array and short-row reduction: the same three products
    added in the same order, so the same values (a sum of zeros may carry the other sign of zero, which
    neither the comparisons nor the ``abs`` that use it can see).
    """
    out = np.multiply(a[:, 0], b[:, 0], dtype=np.float64)
    out += np.multiply(a[:, 1], b[:, 1], dtype=np.float64)
    out += np.multiply(a[:, 2], b[:, 2], dtype=np.float64)
    return out


def _lattice(seed: int) -> np.ndarray:
    """Random values on a periodic 128^3 lattice (flattened float32), one per seed."""
    return np.random.default_rng([seed, 99]).random(_LATTICE**3, dtype=np.float32)


@lru_cache(maxsize=4)
def _lattice_pairs(seed: int) -> np.ndarray:
    """The lattice re-laid for gathering, cached per seed: [128^3, 2] float32, row ``(z * 128 + y) * 128 + x``
    holding the values at (x, y, z) and (x + 1, y, z) (periodic).

    The lattice's own order (value ``x * 128^2 + y * 128 + z``) puts x neighbours 64 KiB apart, so on the
    ground, where x and y vary, nearly every gather misses the cache (measured on a z20 aerial tile: a
    gather of z-paired values in that order 1.0 ms, of these 0.05 ms). Here x is the fastest axis and one
    row gives both ends of a cell's x edge, so value noise does 4 gathers instead of 8, of the same
    values. 16 MiB per seed, where the plain lattice took 8.
    """
    xyz = _lattice(seed).reshape(_LATTICE, _LATTICE, _LATTICE)  # [x, y, z]
    zyx = np.ascontiguousarray(xyz.transpose(2, 1, 0))
    pairs = np.empty((_LATTICE**3, 2), np.float32)
    pairs[:, 0] = zyx.reshape(-1)
    pairs[:, 1] = np.roll(zyx, -1, axis=2).reshape(-1)
    return pairs


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at points [N, 3] (lattice spacing 1, period 128), float32.

    Works on the coordinates as three contiguous rows (``p.T`` copied once by ``floor``) and in place
    where a temporary would be thrown away; every float operation is the one of the plain trilinear
    formula, in its order (sum over x then y corners of ``wx * wy * (wz0 * v(z0) + wz1 * v(z1))``).
    """
    pairs = _lattice_pairs(seed)
    pt = p.T
    f = np.floor(pt, order="C")  # [3, N]
    i = f.astype(np.int64)
    i &= _LATTICE - 1
    np.subtract(pt, f, out=f)
    w = f.astype(np.float32)
    t = 2 * w
    np.subtract(3, t, out=t)
    w *= w
    w *= t  # w * w * (3 - 2 * w)
    j = i[1:] + 1  # +1 cells in y and z (x's comes with the pairs)
    j &= _LATTICE - 1
    yx = [i[1] * _LATTICE, j[0] * _LATTICE]
    yx[0] += i[0]
    yx[1] += i[0]
    zs = [i[2] * (_LATTICE * _LATTICE), j[1] * (_LATTICE * _LATTICE)]
    # v[b][c][:, a]: the lattice value at corner (x_a, y_b, z_c)
    v = [[np.take(pairs, zs[c] + yx[b], axis=0) for c in (0, 1)] for b in (0, 1)]
    wx = [1 - w[0], w[0]]
    wy = [1 - w[1], w[1]]
    wz = [1 - w[2], w[2]]
    out = np.zeros(len(p), np.float32)
    for a in (0, 1):
        for b in (0, 1):
            s = wz[0] * v[b][0][:, a]
            s += wz[1] * v[b][1][:, a]
            s *= wx[a] * wy[b]
            out += s
    return out


def texture(points: np.ndarray, material: np.ndarray, seed: int) -> np.ndarray:
    """Multiplicative texture factor [N] from two octaves of noise at each material's frequency."""
    freq = NOISE_FREQ[material][:, None].astype(np.float64)
    p = points * freq
    n = 0.65 * value_noise(p, seed) + 0.35 * value_noise(p * 4.1, seed + 1)
    return 1.0 + NOISE_AMP[material] * (2.0 * n - 1.0) * 1.6


def albedo(scene: Scene, points: np.ndarray, prim: np.ndarray, seed: int) -> np.ndarray:
    """Base colour x texture at hits [N, 3] of primitives [N] (all valid); facades get windows.

    The glass noise is computed at window hits only (it is per point, so their values are unchanged).
    """
    mesh = scene.mesh
    mat = mesh.material[prim]
    col = np.multiply(mesh.colour[prim], texture(points, mat, seed)[:, None], dtype=np.float64)
    facade = np.flatnonzero(mat == MATERIAL_ID["facade"])
    if len(facade):
        pf = np.take(points, facade, axis=0)
        tan = mesh.tangent[prim[facade]]
        u = pf[:, 0] * tan[:, 0] + pf[:, 1] * tan[:, 1]
        v = pf[:, 2] - CURB_HEIGHT
        u %= 2.6
        v %= FLOOR_HEIGHT
        window = (u > 0.7) & (u < 1.9) & (v > 0.9) & (v < 2.3)
        glass = np.array([0.16, 0.20, 0.26]) * (0.8 + 0.4 * value_noise(pf[window] * 0.5, seed + 2))[:, None]
        col[facade[window]] = glass
    return col


def shade(scene: Scene, points: np.ndarray, normals: np.ndarray, dirs: np.ndarray, prim: np.ndarray,
          light: Lighting, seed: int) -> np.ndarray:
    """Lit colour [N, 3] in [0, 1] of hits: albedo * (ambient + sun * cos * not-in-shadow)."""
    n = normals * np.where(row_dot(normals, dirs) > 0, -1.0, 1.0)[:, None]  # face the viewer
    sun = light.sun_dir
    cos = np.clip(rows_matmul(n, sun), 0.0, None)
    lit = np.flatnonzero(cos > 0)
    shadow = np.zeros(len(points), bool)
    if len(lit):
        origins = np.take(points, lit, axis=0)
        origins += np.take(n, lit, axis=0) * 0.02
        shadow[lit] = scene.occluded(origins, np.broadcast_to(sun, origins.shape))
    sky_fill = 0.75 + 0.25 * n[:, 2]  # surfaces facing up see more sky
    light_rgb = light.ambient * sky_fill[:, None] + (light.direct * cos * ~shadow)[:, None] * np.asarray(
        light.sun_colour)
    col = albedo(scene, points, prim, seed)
    col *= light_rgb
    col *= 1.15
    return np.clip(col, 0.0, 1.0, out=col)


def sky(dirs: np.ndarray, light: Lighting) -> np.ndarray:
    """Sky colour [N, 3]: horizon haze to zenith blue, tinted by the sun, brighter towards it."""
    el = np.clip(dirs[:, 2], 0.0, 1.0)[:, None] ** 0.6
    horizon, zenith = np.array([0.80, 0.85, 0.90]), np.array([0.33, 0.52, 0.82])
    col = horizon * (1 - el) + zenith * el
    glow = np.clip(rows_matmul(dirs, light.sun_dir), 0, 1)[:, None] ** 8 * 0.35
    return np.clip(col * (0.85 + 0.15 * np.asarray(light.sun_colour)) + glow * np.asarray(light.sun_colour), 0, 1)


def lidar_reflectance(material: np.ndarray) -> np.ndarray:
    return REFLECTANCE[material]
