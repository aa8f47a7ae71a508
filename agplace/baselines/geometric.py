"""A non-learned geometric baseline: a LiDAR occupancy raster matched against the edges of an aerial tile.

Nothing is trained. For a query (one LiDAR scan and the vehicle's heading) and a database tile:

1. **raster**: the points between ``z_min`` and ``z_max`` metres above the ground (default 1-6 m: walls,
   trunks, poles, the tops of parked cars; the road, kerbs and low vegetation fall below, and a car's
   LiDAR sees little above 6 m nearby) are rotated north-up with the heading
   (east = cos(yaw) x - sin(yaw) y, north = sin(yaw) x + cos(yaw) y; yaw in ENU radians, 0 = facing
   east, counter-clockwise positive) and counted on a grid of ``downsample`` x the tile's metres per pixel
   that covers the tile's footprint (``crop`` pixels, the model's centre crop). Rows run southward and
   columns eastward, as in the tile; the vehicle (the GNSS position) sits at the continuous position
   (n/2, n/2) of the n x n raster, where the tile builder puts it in the tile. The ground height is the
   ``ground_percentile``-th percentile (default 5) of the heights of the points within ``ground_radius``
   metres (default 10) of the sensor, horizontally: near the vehicle most returns are road, and a low
   percentile ignores the few returns below it (noise, kerbs on the far side) without assuming a sensor
   height. The default raster is occupancy (a cell is 1 when it holds a point): LiDAR density falls
   with range, occupancy does not; ``raster_blur`` optionally smooths it;
2. **edges**: the tile's colour-gradient magnitude (Gaussian blur, then Sobel per channel, the channels'
   magnitudes combined), block-averaged by ``downsample``: building outlines and road edges on a road
   map, roof and shadow outlines (and texture) on a satellite image;
3. **NCC with a shift search**: the zero-mean normalised cross-correlation of the raster with the edge
   window under it, for every shift of up to ``search_m`` metres east and north (the edge image covers
   the footprint plus the search margin; past the tile's edge it is zero). The match is the placement
   that maximises NCC - ``shift_penalty`` x |shift| (metres): a prior for small offsets, because the
   maximum of many placements' NCC also rises for a wrong tile. The result is that score and the best
   shift, the position of the vehicle relative to the tile's centre that the match implies, in metres
   east and north. The LiDAR's mounting (``lidar_to_vehicle``: its offset from the GNSS position and its
   axes in the vehicle frame, read from a KITTI-360-layout calibration; 0.77 m forward in synthtown) is
   applied first, else the offset shows up as a constant along-track shift;
4. **retrieval**: an [Nq, Nd] similarity matrix for Nq queries and Nd tiles, computed for all pairs and
   shifts at once with FFTs (torch), chunked over queries. Satellite and road map are fused ("both") by
   averaging their per-type scores.

Defaults (search +-3 m, penalty 0.05 per metre, no raster blur, 4 px = 0.39 m cells at zoom 20) were
chosen on the validation split of the demo town (``make demo``), never on its test split.

The baseline uses the vehicle's heading (the manifest's ``yaw``, from the GNSS/INS), which the learned
models never see: it is a floor that knows the compass, not a fair competitor of a heading-free model.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from agplace.common.kitti360_calibration import read_lidar_to_vehicle
from agplace.data.io import load_points, load_rgb
from agplace.data.manifest import load_ag_dataset, load_grid, tile_shift
from agplace.retrieval.metrics import recall_table_from_scores

BOTH = "both"  # the fused label: mean of the per-type scores
RASTER_MODES = ("occupancy", "density")
EDGE_MODES = ("sobel", "canny")


@dataclass(frozen=True)
class GeometricParams:
    """The matcher's parameters (defaults: see the module docstring and docs/evaluation.md)."""

    z_min: float = 1.0  # metres above the estimated ground
    z_max: float = 6.0
    ground_percentile: float = 5.0
    ground_radius: float = 10.0  # metres, horizontal, around the sensor
    downsample: int = 4  # raster cell = downsample x metres per tile pixel
    search_m: float = 3.0  # shift search, +- metres east and north (0 = none)
    shift_penalty: float = 0.05  # retrieval score = max over shifts of NCC - shift_penalty x |shift| (metres)
    raster: str = "occupancy"  # occupancy (0/1) or density (log(1 + points))
    raster_blur: float = 0.0  # Gaussian sigma of the raster, in cells (0 = none)
    edge: str = "sobel"  # sobel (gradient magnitude) or canny (binary edges)
    edge_blur: float = 1.5  # Gaussian sigma before the gradient, in tile pixels

    def __post_init__(self):
        if not self.z_max > self.z_min:
            raise ValueError(f"z_max ({self.z_max}) must exceed z_min ({self.z_min})")
        if int(self.downsample) != self.downsample or self.downsample < 1:
            raise ValueError(f"downsample must be a positive integer, got {self.downsample}")
        if not self.search_m >= 0:
            raise ValueError(f"search_m must be >= 0 metres, got {self.search_m}")
        if not self.shift_penalty >= 0:
            raise ValueError(f"shift_penalty must be >= 0 (NCC per metre), got {self.shift_penalty}")
        if self.raster not in RASTER_MODES:
            raise ValueError(f"raster must be one of {RASTER_MODES}, got {self.raster!r}")
        if self.edge not in EDGE_MODES:
            raise ValueError(f"edge must be one of {EDGE_MODES}, got {self.edge!r}")
        if not 0 <= self.ground_percentile <= 100:
            raise ValueError(f"ground_percentile must lie in [0, 100], got {self.ground_percentile}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Grid:
    """The raster and edge-image geometry for one dataset: ``n`` x ``n`` raster cells of ``cell`` metres
    (the footprint), an ``m`` x ``m`` edge image with ``m = n + 2 s`` (``s`` cells of search each side)."""

    mpp: float  # metres per tile pixel
    crop: int  # footprint in tile pixels
    tile_size: int  # tile side in pixels
    downsample: int
    search_cells: int

    @classmethod
    def make(cls, mpp: float, crop: int, tile_size: int, params: GeometricParams) -> Grid:
        if not mpp > 0:
            raise ValueError(f"metres per pixel must be positive, got {mpp}")
        ds = int(params.downsample)
        if crop < ds or crop > tile_size:
            raise ValueError(f"footprint crop {crop} px must lie in [downsample {ds}, tile size {tile_size}]")
        return cls(float(mpp), int(crop), int(tile_size), ds, int(round(params.search_m / (mpp * ds))))

    @property
    def cell(self) -> float:
        return self.mpp * self.downsample

    @property
    def n(self) -> int:
        return self.crop // self.downsample

    @property
    def m(self) -> int:
        return self.n + 2 * self.search_cells

    @property
    def footprint_m(self) -> float:
        return self.n * self.cell

    @property
    def search_m(self) -> float:
        """The search range actually used: whole cells."""
        return self.search_cells * self.cell

    def penalty(self, per_metre: float) -> torch.Tensor:
        """[2s+1, 2s+1] float64: per_metre x the length (metres) of each placement's shift."""
        u = (torch.arange(2 * self.search_cells + 1, dtype=torch.float64) - self.search_cells) * self.cell
        return per_metre * torch.sqrt(u[:, None] ** 2 + u[None] ** 2)

    def shift_metres(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Search indices (u rows, v columns, 0..2s) -> [..., 2] (east, north) metres of the vehicle from
        the tile centre: the raster placed u - s rows down and v - s columns right of centre."""
        s = self.search_cells
        return np.stack([(np.asarray(v) - s) * self.cell, -(np.asarray(u) - s) * self.cell], axis=-1)


# ------------------------------------------------------------------------------------------------ raster

def ground_height(points: np.ndarray, radius: float = 10.0, percentile: float = 5.0, min_points: int = 20) -> float:
    """Robust ground height (sensor frame): the ``percentile``-th percentile of z of the points within
    ``radius`` metres horizontally (all points when fewer than ``min_points`` are that near)."""
    z = points[:, 2]
    near = z[np.hypot(points[:, 0], points[:, 1]) <= radius]
    if len(near) < min_points:
        near = z
    return float(np.percentile(near, percentile))


def rasterise(points: np.ndarray, yaw: float, grid: Grid, params: GeometricParams,
              ground: float | None = None, lidar_to_vehicle: np.ndarray | None = None, blur: bool = True) -> np.ndarray:
    """[n, n] float32 north-up raster of the points between z_min and z_max above the ground.

    points [N, >=3] in the sensor frame; yaw: heading, ENU radians; lidar_to_vehicle: 4x4 transform from
    the LiDAR to the vehicle frame (x forward, y left, z up; :mod:`agplace.common.vehicle_frame`) whose
    origin the GNSS position (the tile's centre) refers to (None: the LiDAR's own axes are the vehicle's
    and it sits at that origin); ground: the ground height in that frame
    (default: :func:`ground_height`). Row 0 is the northern edge, column 0 the western one; the vehicle
    frame's origin is at the raster's centre. blur=False skips ``raster_blur`` (see :func:`blur_raster`).
    """
    if not math.isfinite(yaw):
        raise ValueError("the heading (yaw) is unknown (NaN): the geometric baseline needs it to rotate north-up")
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    n = grid.n
    if len(pts) == 0:
        return np.zeros((n, n), np.float32)
    if lidar_to_vehicle is not None:  # column by column: a [N, 3] x [3, 3] matmul is far slower here
        t = np.asarray(lidar_to_vehicle, np.float64)
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        pts = np.stack([t[i, 0] * x + t[i, 1] * y + t[i, 2] * z + t[i, 3] for i in range(3)], axis=1)
    z0 = ground_height(pts, params.ground_radius, params.ground_percentile) if ground is None else ground
    keep = (pts[:, 2] >= z0 + params.z_min) & (pts[:, 2] <= z0 + params.z_max)
    x, y = pts[keep, 0], pts[keep, 1]
    c, s = math.cos(yaw), math.sin(yaw)
    east, north = c * x - s * y, s * x + c * y
    col = np.floor(east / grid.cell + n / 2).astype(np.int64)
    row = np.floor(-north / grid.cell + n / 2).astype(np.int64)
    inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    counts = np.bincount(row[inside] * n + col[inside], minlength=n * n).reshape(n, n).astype(np.float32)
    img = (counts > 0).astype(np.float32) if params.raster == "occupancy" else np.log1p(counts)
    return blur_raster(img, params) if blur else img


def blur_raster(img: np.ndarray, params: GeometricParams) -> np.ndarray:
    """The raster smoothed by ``raster_blur`` cells (zero outside), tolerance to sub-cell misplacement."""
    if params.raster_blur > 0:
        return cv2.GaussianBlur(img, (0, 0), params.raster_blur, borderType=cv2.BORDER_CONSTANT)
    return img


# ------------------------------------------------------------------------------------------------- edges

def edge_map(tile: np.ndarray, params: GeometricParams) -> np.ndarray:
    """[H, W] float32 edge strength of an RGB (or grey) tile at full resolution."""
    img = np.asarray(tile)
    if img.ndim == 2:
        img = img[:, :, None]
    if params.edge == "canny":
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.shape[2] == 3 else img[:, :, 0]
        if params.edge_blur > 0:
            gray = cv2.GaussianBlur(gray, (0, 0), params.edge_blur)
        return (cv2.Canny(np.ascontiguousarray(gray, dtype=np.uint8), 50, 150) > 0).astype(np.float32)
    f = img.astype(np.float32) / 255.0
    if params.edge_blur > 0:
        f = cv2.GaussianBlur(f, (0, 0), params.edge_blur)
    f = f.reshape(f.shape[0], f.shape[1], -1)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3).reshape(f.shape)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3).reshape(f.shape)
    return np.sqrt((gx * gx + gy * gy).sum(axis=2))


def edge_image(tile: np.ndarray, grid: Grid, params: GeometricParams, shift: tuple[int, int] = (0, 0)
               ) -> np.ndarray:
    """[m, m] float32 edge image of the tile's centre (footprint + search margin), block-averaged to the
    raster's cells; ``shift`` (right, down) tile pixels moves that centre (a road grid's entry). Where the
    search margin reaches past the tile, the border is zero (no edges)."""
    e = edge_map(tile, params)
    h, w = e.shape
    if h != grid.tile_size or w != grid.tile_size:
        raise ValueError(f"tile is {w}x{h} px, the dataset's tiles are {grid.tile_size}x{grid.tile_size}")
    side = grid.m * grid.downsample
    dx, dy = int(shift[0]), int(shift[1])
    pad = max(0, -(-(side - grid.tile_size) // 2) + max(abs(dx), abs(dy)))
    if pad:
        e = np.pad(e, pad)
    start = (grid.tile_size + 2 * pad - side) // 2
    e = e[start + dy:start + dy + side, start + dx:start + dx + side]
    return e.reshape(grid.m, grid.downsample, grid.m, grid.downsample).mean(axis=(1, 3))


# ------------------------------------------------------------------------------------------------- NCC

def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two same-shaped arrays, in [-1, 1] (0 when one is flat)."""
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b / den) if den > 0 else 0.0


def _window_std(edges: torch.Tensor, n: int) -> torch.Tensor:
    """[Nd, m, m] -> [Nd, m-n+1, m-n+1]: sqrt(sum (E - mean)^2) of every n x n window (integral images)."""
    e = edges.double()

    def box(x):
        c = torch.nn.functional.pad(x.cumsum(1).cumsum(2), (1, 0, 1, 0))
        return c[:, n:, n:] - c[:, :-n, n:] - c[:, n:, :-n] + c[:, :-n, :-n]

    s1, s2 = box(e), box(e * e)
    return (s2 - s1 * s1 / (n * n)).clamp_min(0).sqrt()


def _prepare(rasters, edges, n: int, m: int):
    t = torch.as_tensor(np.asarray(rasters, np.float32))
    e = torch.as_tensor(np.asarray(edges, np.float32))
    if t.ndim == 2:
        t = t[None]
    if e.ndim == 2:
        e = e[None]
    if t.shape[1:] != (n, n) or e.shape[1:] != (m, m):
        raise ValueError(f"rasters must be [N, {n}, {n}] and edge images [N, {m}, {m}], got {tuple(t.shape)} "
                         f"and {tuple(e.shape)}")
    t = t - t.mean(dim=(1, 2), keepdim=True)
    tnorm = t.double().flatten(1).norm(dim=1)
    ft = torch.fft.rfft2(torch.nn.functional.pad(t, (0, m - n, 0, m - n)))
    fe = torch.fft.rfft2(e)
    return ft, tnorm, fe, _window_std(e, n)


@functools.lru_cache(maxsize=8)
def _idft_mats(m: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(A [k, m], B [m//2+1, k]) complex64: the inverse real 2-D DFT of a half spectrum, kept to the k x k
    outputs the search needs (B weighs the half spectrum's bins twice, but DC and an even size's Nyquist)."""
    h = m // 2 + 1
    w = torch.full((h,), 2.0, dtype=torch.float64)
    w[0] = 1.0
    if m % 2 == 0:
        w[-1] = 1.0
    out = torch.arange(k, dtype=torch.float64)
    a = torch.exp(2j * math.pi * out[:, None] * torch.arange(m, dtype=torch.float64)[None] / m)
    b = w[:, None] * torch.exp(2j * math.pi * torch.arange(h, dtype=torch.float64)[:, None] * out[None] / m)
    return a.to(torch.complex64), (b / (m * m)).to(torch.complex64)


def _correlate(prod: torch.Tensor, m: int, k: int) -> torch.Tensor:
    """Half spectra [..., m, m//2+1] of correlations -> their first k x k real outputs [..., k, k] float32:
    two small matrix products when k is well below m (several times faster than a full inverse FFT)."""
    if 3 * k <= m:
        a, b = _idft_mats(m, k)
        return (a @ (prod @ b)).real
    return torch.fft.irfft2(prod, s=(m, m))[..., :k, :k]


def _surface(corr: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """corr [..., k, k] correlations, den [..., k, k] -> NCC [..., k, k] float32 (0 where undefined)."""
    den = den.float()
    return torch.where(den > 1e-12, corr.float() / den.clamp_min(1e-12), torch.zeros_like(corr, dtype=torch.float32))


def _best(corr: torch.Tensor, den: torch.Tensor, penalty: torch.Tensor | None = None
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """(best score [...], flat argmax over k x k) of :func:`_surface` minus ``penalty`` [k, k]."""
    surf = _surface(corr, den)
    if penalty is not None:
        surf = surf - penalty
    best, arg = surf.flatten(-2).max(dim=-1)
    return best, arg


def ncc_surfaces(rasters, edges, grid: Grid) -> np.ndarray:
    """Pairwise NCC of every placement: rasters [N, n, n], edge images [N, m, m] -> [N, 2s+1, 2s+1]; entry
    [i, u, v] places raster i u rows and v columns into edge image i (centred at u = v = s; metres with
    :meth:`Grid.shift_metres`). Each placement's NCC uses the raster's zero-mean norm and the edge window's
    own mean and norm; a flat raster or window scores 0."""
    n, m, k = grid.n, grid.m, 2 * grid.search_cells + 1
    ft, tnorm, fe, wstd = _prepare(rasters, edges, n, m)
    if len(ft) != len(fe):
        raise ValueError(f"pairwise search needs as many rasters as edge images, got {len(ft)} and {len(fe)}")
    with torch.no_grad():
        return _surface(_correlate(ft.conj() * fe, m, k), tnorm[:, None, None] * wstd).numpy()


def ncc_search(rasters, edges, grid: Grid, penalty: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise: rasters [N, n, n] with edge images [N, m, m] (pair i with i; a single 2-D pair works too).

    Returns (scores [N] float32, shifts [N, 2] metres east, north of the best placement): the maximum over
    placements of NCC - ``penalty`` x shift length in metres (with penalty 0, the NCC, in [-1, 1]).
    """
    surf = ncc_surfaces(rasters, edges, grid)
    if penalty:
        surf = surf - grid.penalty(penalty).numpy().astype(np.float32)
    k = surf.shape[-1]
    flat = surf.reshape(len(surf), -1)
    arg = flat.argmax(axis=1)
    return flat[np.arange(len(flat)), arg], grid.shift_metres(arg // k, arg % k)


def match(raster: np.ndarray, edges: np.ndarray, grid: Grid, penalty: float = 0.0
          ) -> tuple[float, tuple[float, float]]:
    """One raster [n, n] against one edge image [m, m]: (score, (east, north) metres of the best shift)."""
    s, sh = ncc_search(raster[None], edges[None], grid, penalty)
    return float(s[0]), (float(sh[0, 0]), float(sh[0, 1]))


def score_matrix(rasters, edges, grid: Grid, penalty: float = 0.0, chunk_bytes: int = 256 << 20,
                 progress: bool = False, desc: str = "geometric NCC") -> tuple[np.ndarray, np.ndarray]:
    """All pairs: rasters [Nq, n, n] x edge images [Nd, m, m] -> (scores [Nq, Nd] float32, higher =
    better; shifts [Nq, Nd, 2] float32 metres east, north of each pair's best placement). A pair's score
    is the maximum over placements of NCC - ``penalty`` x shift length in metres (see :func:`ncc_search`).

    One FFT per raster and per edge image; the spectra's products and their inverse transforms (to the
    search's outputs only) run over chunks of queries holding about ``chunk_bytes`` of spectra each.
    """
    n, m, k = grid.n, grid.m, 2 * grid.search_cells + 1
    ft, tnorm, fe, wstd = _prepare(rasters, edges, n, m)
    nq, nd = len(ft), len(fe)
    scores = np.zeros((nq, nd), np.float32)
    arg = np.zeros((nq, nd), np.int64)
    per_query = max(1, nd * m * (m // 2 + 1) * 8 * 3)  # complex product + real output + slack
    step = max(1, int(chunk_bytes // per_query))
    pen = grid.penalty(penalty).float() if penalty else None
    wstd = wstd.float()
    with torch.no_grad():
        for a in tqdm(range(0, nq, step), desc=desc, disable=not progress, unit="chunk", leave=False):
            b = min(nq, a + step)
            corr = _correlate(ft[a:b, None].conj() * fe[None], m, k)
            best, am = _best(corr, tnorm[a:b, None, None, None].float() * wstd[None], pen)
            scores[a:b], arg[a:b] = best.numpy(), am.numpy()
    return scores, grid.shift_metres(arg // k, arg % k).astype(np.float32)


# --------------------------------------------------------------------------------------- frames and tiles

def grid_for(meta: dict, crop: int | None, params: GeometricParams) -> Grid:
    """The :class:`Grid` of an AG dataset's meta.json (``metres_per_pixel``, ``size_px``) for a footprint of
    ``crop`` tile pixels (default: the whole tile)."""
    try:
        mpp = float(meta["metres_per_pixel"])
        size = int(meta.get("size_px", meta.get("size")))
    except (KeyError, TypeError, ValueError):
        raise ValueError("meta.json lacks metres_per_pixel / size_px, which the geometric baseline needs") from None
    return Grid.make(mpp, size if crop is None else int(crop), size, params)


def kitti360_lidar_to_vehicle(source_root: Path | str | None) -> np.ndarray | None:
    """The Velodyne-to-vehicle 4x4 transform (vehicle frame: x forward, y left, z up, origin at the pose
    origin) of a raw log in the KITTI-360 layout (synthtown's too), read from its calibration: the
    mounting ``calib_cam_to_pose @ inv(calib_cam_to_velo)`` turned from the pose frame's axes (KITTI-360's:
    x forward, y right, z down) into the vehicle's
    (:func:`agplace.common.kitti360_calibration.read_lidar_to_vehicle`); None when its calibration files are
    absent."""
    if not source_root:
        return None
    return read_lidar_to_vehicle(source_root)


def resolve_lidar_to_vehicle(spec, source_root: Path | str | None, frames: Sequence = ()
                             ) -> tuple[np.ndarray | list[np.ndarray] | None, str]:
    """(4x4 transform, a list of them (one per frame of ``frames``), or None; description) for ``spec``:
    ``"auto"`` (the frames' own per-sequence calibration from meta.json when they carry one, nuScenes';
    else the KITTI-360 calibration of the source root when it has one; else none), ``None`` / ``"none"``,
    (forward, left) metres of the LiDAR from the pose origin, or a 4x4 matrix (LiDAR -> vehicle frame: x
    forward, y left, z up)."""
    if spec is None or (isinstance(spec, str) and spec == "none"):
        return None, "none (LiDAR at the GNSS position)"
    if isinstance(spec, str):
        if spec != "auto":
            raise ValueError(f"lidar_to_vehicle must be 'auto', 'none', (forward, left) or a 4x4 matrix, got {spec!r}")
        own = [getattr(f, "lidar_to_vehicle", None) for f in frames]
        if own and all(t is not None for t in own):
            per_seq = {f.seq: t for f, t in zip(frames, own)}
            t0 = np.asarray(next(iter(per_seq.values())))
            return [np.asarray(t, np.float64) for t in own], (
                f"each sequence's calibration in meta.json ({len(per_seq)} sequences; the first: LiDAR "
                f"{t0[0, 3]:+.2f} m forward, {t0[1, 3]:+.2f} m left of the pose origin)")
        if any(t is not None for t in own):
            raise ValueError("some frames carry their sequence's LiDAR calibration and some do not")
        t = kitti360_lidar_to_vehicle(source_root)
        if t is None:
            return None, "none (no KITTI-360 calibration in the source root: LiDAR taken at the GNSS position)"
        return t, (f"KITTI-360 calibration of {source_root}: LiDAR {t[0, 3]:+.2f} m forward, {t[1, 3]:+.2f} m "
                   f"left of the pose origin")
    a = np.asarray(spec, np.float64)
    if a.shape == (2,):
        t = np.eye(4)
        t[:2, 3] = a
        return t, f"LiDAR {a[0]:+.2f} m forward, {a[1]:+.2f} m left of the pose origin (given)"
    if a.shape != (4, 4):
        raise ValueError(f"lidar_to_vehicle must be (forward, left) or 4x4, got shape {a.shape}")
    return a, f"LiDAR {a[0, 3]:+.2f} m forward, {a[1, 3]:+.2f} m left of the pose origin (given)"


def frame_rasters(frames: Sequence, grid: Grid, params: GeometricParams, progress: bool = False,
                  desc: str = "LiDAR rasters", lidar_to_vehicle: np.ndarray | list[np.ndarray] | None = None
                  ) -> np.ndarray:
    """[N, n, n] rasters of frames with ``lidar`` and ``yaw`` (agplace.data.Frame); errors name the frame.
    ``lidar_to_vehicle``: one 4x4 for every frame, or a list with one per frame (see :func:`rasterise`)."""
    per_frame = isinstance(lidar_to_vehicle, list)
    if per_frame and len(lidar_to_vehicle) != len(frames):
        raise ValueError(f"{len(lidar_to_vehicle)} LiDAR mountings for {len(frames)} frames")
    out = np.zeros((len(frames), grid.n, grid.n), np.float32)
    for i, f in enumerate(tqdm(frames, desc=desc, disable=not progress, leave=False)):
        if f.lidar is None:
            raise ValueError(f"{f.seq}/{f.frame}: no LiDAR scan, which the geometric baseline needs")
        try:
            out[i] = rasterise(load_points(Path(f.lidar), getattr(f, "lidar_format", "")), float(f.yaw), grid, params,
                               lidar_to_vehicle=lidar_to_vehicle[i] if per_frame else lidar_to_vehicle)
        except ValueError as e:
            raise ValueError(f"{f.lidar} ({f.seq}/{f.frame}): {e}") from None
    return out


def tile_edges(items: Sequence, maptype: str, grid: Grid, params: GeometricParams, progress: bool = False,
               desc: str | None = None) -> np.ndarray:
    """[N, m, m] edge images of the ``maptype`` tiles of frames or grid tiles (anything with ``tiles``)."""
    out = np.zeros((len(items), grid.m, grid.m), np.float32)
    for i, it in enumerate(tqdm(items, desc=desc or f"{maptype} edges", disable=not progress, leave=False)):
        path = Path(it.tiles[maptype])
        try:
            out[i] = edge_image(load_rgb(path), grid, params, tile_shift(it))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    return out


@dataclass
class GeometricScores:
    """Per label (a map type or ``both``): scores [Nq, Nd] (higher = better); per map type: shifts
    [Nq, Nd, 2] (metres east, north of the best placement)."""

    scores: dict[str, np.ndarray]
    shifts: dict[str, np.ndarray]
    grid: Grid
    params: GeometricParams


def maptype_sets(labels: Sequence[str], available: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """Label -> map types averaged for it; ``both`` = every available map type (at least two)."""
    sets = {}
    for lab in labels:
        types = tuple(available) if lab == BOTH else (lab,)
        if lab == BOTH and len(types) < 2:
            raise ValueError(f"'{BOTH}' needs two map types, the dataset has {list(available)}")
        missing = [t for t in types if t not in available]
        if missing:
            raise ValueError(f"map type {missing[0]!r} is not in the dataset (it has {list(available)})")
        sets[lab] = types
    return sets


def geometric_scores(queries: Sequence, database: Sequence, labels: Sequence[str], available: Sequence[str],
                     grid: Grid, params: GeometricParams = GeometricParams(), progress: bool = False,
                     log: Callable[[str], None] | None = None,
                     lidar_to_vehicle: np.ndarray | list[np.ndarray] | None = None) -> GeometricScores:
    """Similarity matrices of queries (frames with LiDAR and yaw) against database items (frames or grid
    tiles) for every label; ``both`` averages the per-type NCC scores. lidar_to_vehicle: see
    :func:`frame_rasters`."""
    sets = maptype_sets(labels, available)
    needed = [t for t in available if any(t in s for s in sets.values())]
    rasters = frame_rasters(queries, grid, params, progress, lidar_to_vehicle=lidar_to_vehicle)
    empty = int((rasters.reshape(len(rasters), -1).max(axis=1) <= 0).sum()) if len(rasters) else 0
    if empty and log:
        log(f"geometric baseline: {empty} of {len(rasters)} query rasters are empty (no point between "
            f"{params.z_min:g} and {params.z_max:g} m above the ground): they score 0 against every tile")
    per_type, shifts = {}, {}
    for t in needed:
        edges = tile_edges(database, t, grid, params, progress)
        per_type[t], shifts[t] = score_matrix(rasters, edges, grid, params.shift_penalty, progress=progress,
                                              desc=f"{t} NCC")
    scores = {lab: per_type[s[0]] if len(s) == 1 else np.mean([per_type[t] for t in s], axis=0).astype(np.float32)
              for lab, s in sets.items()}
    return GeometricScores(scores, shifts, grid, params)


def geometric_recall_frames(queries: Sequence, database: Sequence, meta: dict, maptypes: Sequence[str] = ("roadmap",),
                            thresholds: Sequence[float] = (25.0,), ks: Sequence[int] = (1, 5, 10),
                            params: GeometricParams = GeometricParams(), crop: int | None = 256,
                            lidar_to_vehicle="auto", progress: bool = False) -> dict:
    """{label: RecallTable} of the baseline for given query frames (agplace.data.Frame: LiDAR, yaw, xy)
    against database items (frames or grid tiles: tiles, xy) of a dataset with ``meta`` (its meta.json:
    metres_per_pixel, size_px, maptypes, source_root). ``maptypes``: map types or ``both``; ``crop``: the
    footprint in tile pixels (the model's ``data.tile_crop``; None = the whole tile); ``lidar_to_vehicle``: see
    :func:`resolve_lidar_to_vehicle` (default: the source root's KITTI-360 calibration when present)."""
    grid = grid_for(meta, crop, params)
    to_pose, _ = resolve_lidar_to_vehicle(lidar_to_vehicle, meta.get("source_root"), queries)
    res = geometric_scores(queries, database, list(maptypes), list(meta["maptypes"]), grid, params, progress,
                           lidar_to_vehicle=to_pose)
    q_xy = np.array([f.xy for f in queries], np.float64).reshape(-1, 2)
    d_xy = np.array([f.xy for f in database], np.float64).reshape(-1, 2)
    return {lab: recall_table_from_scores(s, q_xy, d_xy, ks=ks, thresholds=thresholds)
            for lab, s in res.scores.items()}


def geometric_recall(dataset_root: Path | str, split: str = "test", maptypes: Sequence[str] = ("roadmap",),
                     thresholds: Sequence[float] = (25.0,), ks: Sequence[int] = (1, 5, 10),
                     params: GeometricParams = GeometricParams(), crop: int | None = 256, val_ratio: float = 0.1,
                     source_root: Path | str | None = None, database: str = "frames",
                     lidar_to_vehicle="auto", progress: bool = False) -> dict:
    """The baseline's recall on a split of an AG dataset: {label: RecallTable} for each of ``maptypes``
    (map types or ``both``), the database being the split's own frames' tiles (``frames``, the paper's
    protocol) or the dataset's grid (``grid``). ``val_ratio`` carves the validation split as training
    does; ``source_root``: the raw log when it has moved; the rest as :func:`geometric_recall_frames`.
    """
    ds = load_ag_dataset(dataset_root, None, val_ratio, source_root)
    queries = ds.split(split)
    if not queries:
        raise ValueError(f"{ds.root}: the {split} split has no frames")
    db = load_grid(ds) if database == "grid" else queries
    meta = dict(ds.meta, source_root=source_root or ds.meta.get("source_root"))
    return geometric_recall_frames(queries, db, meta, maptypes, thresholds, ks, params, crop, lidar_to_vehicle,
                                   progress)


def shift_summary(shifts: np.ndarray) -> dict:
    """{"mean_m", "median_m", "p90_m", "n"} of the magnitudes of [N, 2] shifts (metres)."""
    mag = np.hypot(shifts[:, 0], shifts[:, 1]) if len(shifts) else np.zeros(0)
    if not len(mag):
        return {"mean_m": float("nan"), "median_m": float("nan"), "p90_m": float("nan"), "n": 0}
    return {"mean_m": float(mag.mean()), "median_m": float(np.median(mag)), "p90_m": float(np.percentile(mag, 90)),
            "n": int(len(mag))}
