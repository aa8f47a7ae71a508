"""Surface materials of the synthetic town: colour, LiDAR reflectance, texture and road-map class.

Every triangle of the world mesh carries a material id and an RGB base colour (so each building, tree
and car has its own colour while sharing a material's texture and reflectance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    name: str
    colour: tuple[float, float, float]  # default base RGB in [0, 1]
    reflectance: float  # LiDAR intensity at normal incidence, [0, 1]
    noise_freq: float  # texture noise frequency in cycles per metre
    noise_amp: float  # relative amplitude of the texture noise


# Order defines the ids; 0 is reserved for "no hit" (sky / outside the world).
MATERIALS: tuple[Material, ...] = (
    Material("none", (0.0, 0.0, 0.0), 0.0, 1.0, 0.0),
    Material("asphalt", (0.27, 0.27, 0.29), 0.12, 2.0, 0.10),
    Material("marking", (0.92, 0.92, 0.88), 0.75, 4.0, 0.04),
    Material("sidewalk", (0.64, 0.62, 0.58), 0.30, 1.5, 0.07),
    Material("curb", (0.72, 0.72, 0.70), 0.35, 3.0, 0.05),
    Material("grass", (0.30, 0.47, 0.20), 0.45, 1.2, 0.18),
    Material("plaza", (0.76, 0.69, 0.58), 0.35, 1.0, 0.10),
    Material("yard", (0.45, 0.50, 0.34), 0.40, 0.8, 0.15),
    Material("facade", (0.85, 0.80, 0.70), 0.50, 0.7, 0.05),
    Material("roof", (0.60, 0.30, 0.22), 0.25, 1.5, 0.10),
    Material("trunk", (0.33, 0.24, 0.16), 0.30, 2.0, 0.10),
    Material("canopy", (0.20, 0.40, 0.15), 0.55, 1.0, 0.25),
    Material("car_body", (0.50, 0.10, 0.10), 0.60, 0.5, 0.03),
    Material("car_glass", (0.08, 0.10, 0.12), 0.05, 0.5, 0.02),
    Material("field", (0.40, 0.50, 0.28), 0.40, 0.3, 0.20),
)
MATERIAL_ID = {m.name: i for i, m in enumerate(MATERIALS)}
REFLECTANCE = np.array([m.reflectance for m in MATERIALS], dtype=np.float32)
NOISE_FREQ = np.array([m.noise_freq for m in MATERIALS], dtype=np.float32)
NOISE_AMP = np.array([m.noise_amp for m in MATERIALS], dtype=np.float32)

# Roof and facade colours go together, as in real towns: (roof RGB, facade RGB) pairs, jittered per
# building. Roofs stay clear of asphalt grey so an aerial view never mistakes a roof for a road.
BUILDING_STYLES: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.66, 0.30, 0.20), (0.90, 0.85, 0.72)),  # terracotta tiles, cream render
    ((0.55, 0.22, 0.18), (0.80, 0.62, 0.50)),  # red-brown tiles, brick
    ((0.38, 0.55, 0.48), (0.82, 0.80, 0.74)),  # patinated copper, sandstone
    ((0.78, 0.74, 0.66), (0.70, 0.68, 0.64)),  # gravel flat roof, concrete
    ((0.47, 0.33, 0.24), (0.88, 0.86, 0.82)),  # brown tiles, white render
    ((0.72, 0.52, 0.30), (0.93, 0.88, 0.76)),  # ochre tiles, pale yellow
)

CAR_COLOURS = (
    (0.75, 0.75, 0.77), (0.12, 0.12, 0.13), (0.55, 0.08, 0.08), (0.10, 0.20, 0.45),
    (0.85, 0.85, 0.85), (0.35, 0.36, 0.38), (0.15, 0.30, 0.18),
)

# Flat cartographic palette (RGB 0-255) of the road-map tiles, by material name; others -> background.
ROADMAP_BACKGROUND = (236, 233, 226)
ROADMAP_COLOURS = {
    "asphalt": (255, 255, 255),
    "marking": (255, 255, 255),
    "grass": (200, 228, 186),
    "plaza": (234, 228, 216),
    "roof": (214, 204, 194),
    "facade": (214, 204, 194),
    "field": (226, 236, 212),
}
ROADMAP_ROAD_CASING = (188, 188, 190)
ROADMAP_BUILDING_OUTLINE = (176, 166, 156)
