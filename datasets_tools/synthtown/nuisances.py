"""The nuisances of real aerial-ground data, each a switch of ``datasets_tools synthtown`` (all off by default).

Real drives and real tiles disagree in ways synthtown's exact world does not; each field of
:class:`Nuisances` brings one back, with the physical reason for its default strength in :data:`REALISM`
(``--realism`` turns them all on at those strengths):

- **GNSS error as receivers make it** (``gnss_bias_m``, ``gnss_walk_m``, ``gnss_tau_s``): per drive a
  constant bias plus a first-order Gauss-Markov process (correlation time ``gnss_tau_s``), per axis, added
  to the OXTS latitude and longitude; ``gnss_heading_deg`` is the same kind of process on the OXTS yaw, the
  heading a GNSS-derived course brings. An automotive single-frequency receiver is off by a few metres,
  slowly varying (tens of seconds): REALISM's bias 1.0 m and walk 1.5 m per axis make about 2.5 m
  horizontal RMS. ``poses.txt`` stays exact (the truth the evaluation measures against).
- **Aerial misregistration** (``misregistration_m``): each map type's pyramid shows the world displaced by
  a smooth field of its own (:class:`MisregistrationField`: a constant offset and three long waves), about
  ``misregistration_m`` RMS; published checks of commercial satellite imagery in cities report one to a
  few metres. Satellite and road map are displaced by different fields.
- **Off-nadir satellite imagery** (``off_nadir_deg``): the satellite pyramid is an orthorectified
  off-nadir view (:class:`OffNadirView`): each 250 m capture strip (north-south) is seen from its own view
  angle, drawn between a third of ``off_nadir_deg`` and ``off_nadir_deg``, and azimuth, and rectified to the
  ground, so roofs lean away from their footprints by height x tan(angle) and the facades facing the
  satellite show; the road map stays planimetric. Commercial city imagery is typically captured 10-30
  degrees off nadir.
- **Another capture time** (``changed_buildings``, ``foliage``): the aerial capture (tiles and road map) is
  of another time than the drives: besides its own parked cars (always), a fraction ``changed_buildings`` of
  the buildings differs, half demolished since the capture (in the tiles only) and half built since (in
  the drives only), and with ``foliage`` the capture's season differs: tree crowns thinner by up to 60 %
  (leaf-off) and grass, fields and crowns turned towards dry colours by up to 60 %. REALISM: 4 % of the
  buildings (a few years between capture and drive) and foliage 0.5.
- **A living street** (``cars_per_km``, ``people_per_km``): cars driving in the lanes and pedestrians
  walking on the sidewalks during the drives, occluding camera and LiDAR, never in the tiles
  (:mod:`datasets_tools.synthtown.traffic`). REALISM: 3 cars and 10 pedestrians per km of road.
- **Camera exposure and white balance** (``exposure_ev``, ``white_balance``): the camera image scaled by a
  gain that drifts along the drive (Gauss-Markov, ``exposure_ev`` EV standard deviation, 20 s) and each
  colour channel by its own drifting gain (log standard deviation ``white_balance``, 60 s), as auto
  exposure and auto white balance do.
- **JPEG tiles** (``tile_jpeg_quality``): the satellite tiles pass through JPEG at that quality, as tile
  servers deliver imagery (road maps stay lossless PNG, as servers give them).

Everything is drawn from generators keyed by the town's seed, the drive or map type and a tag of its own:
the same seed gives the same bytes, and switching one nuisance on changes nothing the others draw.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from functools import cached_property

import cv2
import numpy as np

_GNSS_TAG, _HEADING_TAG, _FIELD_TAG, _CAMERA_TAG, _VIEW_TAG, _CHANGE_TAG = 8, 9, 10, 11, 12, 13
DRY = (0.55, 0.50, 0.32)  # the colour grass, fields and crowns turn towards in another season
SEASON_MATERIALS = ("grass", "field", "canopy")
OFF_NADIR_STRIP_M = 250.0  # the width of a capture strip (strips run north-south)
EXPOSURE_TAU_S = 20.0
WHITE_BALANCE_TAU_S = 60.0


@dataclass(frozen=True)
class Nuisances:
    """Which nuisances a town has and how strong (0: off). See the module docstring for each.

    Attributes:
        gnss_bias_m: standard deviation per axis of each drive's constant GNSS bias, metres.
        gnss_walk_m: standard deviation per axis of the Gauss-Markov GNSS error, metres.
        gnss_tau_s: its correlation time, seconds (also the heading error's).
        gnss_heading_deg: standard deviation of the Gauss-Markov heading error, degrees.
        misregistration_m: RMS of each map type's displacement field, metres.
        off_nadir_deg: the largest view angle of the satellite's capture strips, degrees (below 60).
        changed_buildings: the fraction of buildings that differ between the aerial capture and the drives.
        foliage: how far the capture's season differs (0: the same; 1: leaf-off crowns, dry grass).
        cars_per_km, people_per_km: moving cars and pedestrians per km of road during the drives.
        exposure_ev: standard deviation of the camera's exposure drift, EV (stops).
        white_balance: standard deviation of each colour channel's log gain drift.
        tile_jpeg_quality: JPEG quality the satellite tiles pass through (1-100; 0: lossless).
    """

    gnss_bias_m: float = 0.0
    gnss_walk_m: float = 0.0
    gnss_tau_s: float = 30.0
    gnss_heading_deg: float = 0.0
    misregistration_m: float = 0.0
    off_nadir_deg: float = 0.0
    changed_buildings: float = 0.0
    foliage: float = 0.0
    cars_per_km: float = 0.0
    people_per_km: float = 0.0
    exposure_ev: float = 0.0
    white_balance: float = 0.0
    tile_jpeg_quality: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"nuisance {f.name} must be a finite number >= 0, got {v!r}")
        if self.gnss_tau_s <= 0:
            raise ValueError(f"gnss_tau_s must be > 0 seconds, got {self.gnss_tau_s}")
        if self.changed_buildings > 1 or self.foliage > 1:
            raise ValueError(f"changed_buildings and foliage must lie in [0, 1], got {self.changed_buildings} and "
                             f"{self.foliage}")
        if self.off_nadir_deg >= 60:
            raise ValueError(f"off_nadir_deg must be below 60 degrees, got {self.off_nadir_deg}")
        if self.tile_jpeg_quality > 100 or self.tile_jpeg_quality != int(self.tile_jpeg_quality):
            raise ValueError(f"tile_jpeg_quality must be an integer 0-100, got {self.tile_jpeg_quality}")

    def active(self) -> dict:
        """The nuisances switched on, {field: value} (``gnss_tau_s`` with a GNSS error), for synthtown.json;
        empty for a clean town, whose parameters stay those of a town made before nuisances existed."""
        on = {f.name: getattr(self, f.name) for f in fields(self)
              if f.name != "gnss_tau_s" and getattr(self, f.name)}
        if self.gnss_walk_m or self.gnss_heading_deg:
            on["gnss_tau_s"] = self.gnss_tau_s
        return on

    def to_dict(self) -> dict:
        return asdict(self)

    def position_margin_m(self, gnss_noise_m: float = 0.0) -> float:
        """How much farther than the true positions the GNSS positions reach (4 standard deviations of the
        GNSS error, ``gnss_noise_m`` included): the tile pyramid is widened by it, so that every frame's
        tile and the grid around the frames stay inside it (0 for exact GNSS)."""
        return 4.0 * math.hypot(gnss_noise_m, self.gnss_bias_m, self.gnss_walk_m)


CLEAN = Nuisances()
"""No nuisance: synthtown's exact world (the default)."""

REALISM = Nuisances(gnss_bias_m=1.0, gnss_walk_m=1.5, gnss_tau_s=30.0, gnss_heading_deg=1.0,
                    misregistration_m=2.0, off_nadir_deg=30.0, changed_buildings=0.04, foliage=0.5,
                    cars_per_km=3.0, people_per_km=10.0, exposure_ev=0.3, white_balance=0.05, tile_jpeg_quality=80)
"""Every nuisance at its documented default strength (``--realism``)."""


def gauss_markov(times: np.ndarray, sd: float, tau: float, rng: np.random.Generator, dims: int = 1) -> np.ndarray:
    """A stationary first-order Gauss-Markov process sampled at ``times`` [F] (seconds, increasing):
    [F, dims], each column of standard deviation ``sd`` and autocorrelation exp(-dt / tau)."""
    times = np.asarray(times, np.float64)
    out = np.zeros((len(times), dims))
    if not len(times) or sd == 0:
        return out
    noise = rng.standard_normal((len(times), dims))
    out[0] = sd * noise[0]
    for k in range(1, len(times)):
        a = math.exp(-(times[k] - times[k - 1]) / tau)
        out[k] = a * out[k - 1] + sd * math.sqrt(max(0.0, 1.0 - a * a)) * noise[k]
    return out


def gnss_errors(nz: Nuisances, times: np.ndarray, seed: int, drive: int) -> tuple[np.ndarray, np.ndarray]:
    """The GNSS errors of one drive's frames: (east/north metres [F, 2], heading radians [F])."""
    rng = np.random.default_rng([seed, _GNSS_TAG, drive])
    bias = rng.normal(0.0, nz.gnss_bias_m, 2) if nz.gnss_bias_m else np.zeros(2)
    walk = gauss_markov(times, nz.gnss_walk_m, nz.gnss_tau_s, rng, 2)
    heading = gauss_markov(times, math.radians(nz.gnss_heading_deg), nz.gnss_tau_s,
                           np.random.default_rng([seed, _HEADING_TAG, drive]))[:, 0]
    return bias + walk, heading


def camera_gains(nz: Nuisances, times: np.ndarray, seed: int, drive: int) -> np.ndarray | None:
    """Per frame, the RGB gains [F, 3] the camera's exposure and white balance drift apply, or None when
    both are off."""
    if not (nz.exposure_ev or nz.white_balance):
        return None
    rng = np.random.default_rng([seed, _CAMERA_TAG, drive])
    ev = gauss_markov(times, nz.exposure_ev, EXPOSURE_TAU_S, rng)  # [F, 1], stops
    wb = gauss_markov(times, nz.white_balance, WHITE_BALANCE_TAU_S, rng, 3)  # [F, 3], log gains
    return np.exp2(ev) * np.exp(wb)


def apply_gains(rgb: np.ndarray, gains) -> np.ndarray:
    """An [h, w, 3] uint8 image times per-channel ``gains`` (3 floats), rounded and clipped to uint8."""
    return np.clip(np.round(rgb.astype(np.float32) * np.asarray(gains, np.float32)), 0, 255).astype(np.uint8)


def jpeg_roundtrip(bgr: np.ndarray, quality: int) -> np.ndarray:
    """A BGR uint8 image as it comes back from JPEG at ``quality`` (its blocks, ringing and chroma loss)."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


@dataclass(frozen=True)
class MisregistrationField:
    """How far one map type's imagery is displaced from the truth, a smooth field over the town in metres:
    a constant offset of 0.75 ``amplitude_m`` in a random direction plus three plane waves (wavelengths
    150-600 m, random directions and phases) of 0.35 ``amplitude_m`` each, about ``amplitude_m`` RMS over
    the town and never more than 1.8 ``amplitude_m``. Drawn from (seed, the map type's index)."""

    amplitude_m: float
    seed: int
    style_index: int

    @cached_property
    def _waves(self):
        """(offset [2], wave directions [3], wavelengths [3], displacement directions [3], phases [3]),
        drawn once per field."""
        rng = np.random.default_rng([self.seed, _FIELD_TAG, self.style_index])
        theta = rng.uniform(0, 2 * math.pi)
        offset = 0.75 * self.amplitude_m * np.array([math.cos(theta), math.sin(theta)])
        k_dir = rng.uniform(0, 2 * math.pi, 3)  # each wave's propagation direction
        wavelength = rng.uniform(150.0, 600.0, 3)
        d_dir = rng.uniform(0, 2 * math.pi, 3)  # each wave's displacement direction
        phase = rng.uniform(0, 2 * math.pi, 3)
        return offset, k_dir, wavelength, d_dir, phase

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The displacement (dx, dy) in metres at local positions x, y (metres, any equal shapes)."""
        offset, k_dir, wavelength, d_dir, phase = self._waves
        dx = np.full(np.shape(x), offset[0])
        dy = np.full(np.shape(y), offset[1])
        for kd, lam, dd, ph in zip(k_dir, wavelength, d_dir, phase):
            s = 0.35 * self.amplitude_m * np.sin(2 * math.pi * (x * math.cos(kd) + y * math.sin(kd)) / lam + ph)
            dx = dx + s * math.cos(dd)
            dy = dy + s * math.sin(dd)
        return dx, dy


@dataclass(frozen=True)
class OffNadirView:
    """The satellite's view per capture strip: strips of :data:`OFF_NADIR_STRIP_M` along x (east) in the
    town's frame, each with a view angle from nadir drawn uniformly in [max_deg / 3, max_deg] and an azimuth
    (the direction from the ground towards the satellite) uniformly in [0, 360) degrees, from (seed, the
    strip's index)."""

    max_deg: float
    seed: int

    def angles(self, strip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(view angle, azimuth) in radians of each strip index in ``strip`` (integers, any shape)."""
        strip = np.asarray(strip, np.int64)
        theta, phi = np.zeros(strip.shape), np.zeros(strip.shape)
        for s in np.unique(strip):
            rng = np.random.default_rng([self.seed, _VIEW_TAG, int(s) + 2**20])
            t = math.radians(rng.uniform(self.max_deg / 3, self.max_deg))
            theta[strip == s], phi[strip == s] = t, rng.uniform(0, 2 * math.pi)
        return theta, phi

    def rays(self, x: np.ndarray, y: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
        """Rays that reach the ground (z = 0) at (x, y) [N] from the satellite, starting ``height`` above the
        ground: (origins [N, 3], unit directions [N, 3]). A point h above the ground on a ray meets it
        h x tan(angle) from (x, y), towards the satellite: what an orthorectified off-nadir image shows at
        (x, y) is the first surface along that ray."""
        theta, phi = self.angles(np.floor(np.asarray(x) / OFF_NADIR_STRIP_M))
        tan = np.tan(theta)
        toward = np.stack([np.cos(phi), np.sin(phi)], -1)  # horizontal direction to the satellite
        origins = np.concatenate([np.stack([x, y], -1) + height * tan[:, None] * toward,
                                  np.full((len(x), 1), height)], 1)
        dirs = np.concatenate([-np.sin(theta)[:, None] * toward, -np.cos(theta)[:, None]], 1)
        return origins, dirs


def capture_worlds(world, nz: Nuisances, seed: int):
    """(the world the aerial capture shows, the world the drives see) of a town: ``world`` itself for both
    without a capture-time nuisance; otherwise copies with ``changed_buildings`` of the buildings (drawn from
    (seed, a tag of its own)) split into demolished (aerial only) and built (drives only), and the aerial
    trees' crowns thinner by 0.6 ``foliage``."""
    if not (nz.changed_buildings or nz.foliage):
        return world, world
    n = len(world.buildings)
    k = int(round(nz.changed_buildings * n))
    changed = np.random.default_rng([seed, _CHANGE_TAG]).choice(n, k, replace=False) if k else np.zeros(0, int)
    demolished, built = set(changed[: k // 2].tolist()), set(changed[k // 2:].tolist())
    trees = world.trees
    if nz.foliage:
        trees = [replace(t, canopy_radius=t.canopy_radius * (1 - 0.6 * nz.foliage)) for t in world.trees]
    aerial = replace(world, buildings=[b for i, b in enumerate(world.buildings) if i not in built], trees=trees)
    drive = replace(world, buildings=[b for i, b in enumerate(world.buildings) if i not in demolished])
    return aerial, drive


def season_colours(colour: np.ndarray, material: np.ndarray, ids: list[int], foliage: float) -> np.ndarray:
    """Per-triangle colours [T, 3] with the triangles of materials ``ids`` turned 0.6 ``foliage`` of the way
    towards :data:`DRY` (another season's grass, fields and crowns)."""
    out = np.array(colour, np.float64, copy=True)
    mask = np.isin(material, ids)
    a = 0.6 * foliage
    out[mask] = (1 - a) * out[mask] + a * np.asarray(DRY)
    return out
