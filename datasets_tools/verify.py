"""``datasets_tools verify``: the dataset check (:func:`agplace.data.verify.verify`, re-exported) and
:func:`alignment` (``verify --alignment``), the check of the geometry: it places each frame's LiDAR scan
on its own tile with the shift search of ``agplace.baselines.geometric`` and reports, per drive, how far
off the tile's centre the scan fits (median, 90th percentile, along and across the track).

One frame's best shift is noisy: a street that looks the same a few metres along gives a false peak, and
the magnitude of a noisy vector is biased upwards. GNSS errors and tile misregistration vary slowly along
a drive (tens of seconds, hundreds of metres), so each frame's offset is the peak of the NCC surfaces
summed over the frames within ``track_m`` metres of track around it, each surface less ``shift_penalty``
NCC per metre of shift (a prior for small offsets against look-alike placements metres away), refined
below one raster cell by a parabola through the peak and its neighbours. On synthtown (exact GNSS) the
medians are about 0.03 m. :func:`place_frames` is the costly half (the NCC surfaces) and
:func:`summarise_alignment` the cheap one, so several windows can be compared on one placement
(``benchmarks/alignment_recovery.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agplace.data.verify import VerifyReport as VerifyReport
from agplace.data.verify import verify as verify

# ------------------------------------------------------------------------------------------ alignment

ALIGN_PREFERRED = ("roadmap", "satellite")  # the road map's outlines are sharper than a photo's
TRACK_M = 20.0  # metres of track whose NCC surfaces each frame's offset sums (chosen on tuning town 1)
SHIFT_PENALTY = 0.01  # NCC per metre of shift, the prior for small offsets (chosen on tuning town 1)


@dataclass(frozen=True)
class FrameOffset:
    """Where one frame's LiDAR fits its own tile, metres east and north of the tile's centre (the vehicle's
    position in the tile's imagery): over the track window (``east``, ``north``) and from the frame alone
    (``raw_east``, ``raw_north``, whole raster cells); ``score``: the frame's own best NCC."""

    seq: str
    frame: int
    east: float
    north: float
    raw_east: float
    raw_north: float
    score: float


@dataclass
class SequenceAlignment:
    """One drive. Over its frames with enough structure (``low_structure`` frames see too little above the
    ground to be placed): the magnitudes (metres) of each frame's offset over the track window (median,
    90th percentile, mean) and of the frames' own best shifts (``raw_median_m``); the mean signed offset
    along and across the heading (a constant along-track offset is a LiDAR-to-GNSS lever arm left
    uncorrected); the consensus shift, the peak of the NCC surfaces summed over the whole drive (east,
    north: a constant GNSS or tile bias); the mean NCC score; the frames whose own best shift hit the search
    limit. ``judged``: whether enough frames were placed to judge the drive (``min_frames``); a drive not
    judged is never flagged, and the report says why. ``offsets``: the frames' offsets, in frame order."""

    seq: str
    frames: int
    low_structure: int
    median_m: float
    p90_m: float
    mean_m: float
    along_m: float
    across_m: float
    consensus_en: tuple[float, float]
    mean_score: float
    at_limit: int
    flagged: bool
    judged: bool = True
    raw_median_m: float = float("nan")
    offsets: list[FrameOffset] = field(default_factory=list, repr=False)


@dataclass
class AlignmentReport:
    maptype: str
    search_m: float  # the search range used (whole raster cells)
    cell_m: float
    footprint_m: float
    max_median_m: float
    min_structure_m: float
    lidar_to_vehicle: str  # how the LiDAR was placed relative to the GNSS position
    min_frames: int = 10  # a drive with fewer placed frames is not judged
    track_m: float = 0.0  # each frame's offset sums the surfaces of the frames within this much track
    shift_penalty: float = 0.0  # NCC per metre of shift taken off each frame's surface before the sum
    sequences: list[SequenceAlignment] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # frames that could not be aligned, with the reason

    @property
    def flagged(self) -> list[SequenceAlignment]:
        return [s for s in self.sequences if s.flagged]

    @property
    def unjudged(self) -> list[SequenceAlignment]:
        """The drives with too few placed frames (under ``min_frames``) to say whether they are aligned."""
        return [s for s in self.sequences if not s.judged]

    def text(self) -> str:
        head = (f"{'sequence':<28} {'frames':>6} {'low':>4} {'median m':>8} {'p90 m':>6} {'mean m':>6} "
                f"{'1-frame m':>9} {'along m':>7} {'across m':>8} {'consensus E,N m':>15} {'NCC':>5} {'at limit':>8}")
        lines = [f"alignment: LiDAR raster (points 1-6 m above the ground, north-up with the manifest's yaw) vs "
                 f"each frame's own {self.maptype} tile; shift search +-{self.search_m:.2f} m in {self.cell_m:.2f} m "
                 f"cells over a {self.footprint_m:.1f} m footprint; LiDAR offset: {self.lidar_to_vehicle}",
                 f"frames with under {self.min_structure_m:g} m of occupied cells are 'low' structure and left out; "
                 f"a drive is flagged when its median over at least {self.min_frames} placed frames exceeds "
                 f"{self.max_median_m:g} m; each frame's offset is the peak of the surfaces summed over "
                 f"{self.track_m:g} m of track around it, less {self.shift_penalty:g} NCC per metre of shift "
                 "(1-frame: the frames' own best shifts)",
                 head, "-" * len(head)]
        for s in self.sequences:
            e, n = s.consensus_en
            lines.append(f"{s.seq:<28} {s.frames:>6} {s.low_structure:>4} {s.median_m:>8.2f} {s.p90_m:>6.2f} "
                         f"{s.mean_m:>6.2f} {s.raw_median_m:>9.2f} {s.along_m:>+7.2f} {s.across_m:>+8.2f} {f'{e:+.2f},{n:+.2f}':>15} "
                         f"{s.mean_score:>5.2f} {s.at_limit:>8}" + ("  FLAGGED" if s.flagged else "")
                         + ("" if s.judged else f"  too few frames to judge (under {self.min_frames})"))
        if self.skipped:
            lines.append(f"{len(self.skipped)} frames skipped (e.g. {self.skipped[0]})")
        return "\n".join(lines)

    def offsets_csv(self) -> str:
        """Every placed frame's offset, one row each (``seq,frame,east_m,north_m,raw_east_m,raw_north_m,ncc``):
        added to the frame's position, the tile centre that fits its LiDAR (what ``build --position-offsets``
        does with the file, :mod:`datasets_tools.position_offsets`)."""
        rows = ["seq,frame,east_m,north_m,raw_east_m,raw_north_m,ncc"]
        rows += [f"{o.seq},{o.frame},{o.east:.3f},{o.north:.3f},{o.raw_east:.3f},{o.raw_north:.3f},{o.score:.4f}"
                 for s in self.sequences for o in s.offsets]
        return "\n".join(rows) + "\n"


def subcell_peaks(surfaces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The peaks of surfaces [N, k, k] as continuous (row, column) indices [N] each: the argmax, moved by
    the vertex of the parabola through it and its two neighbours along each axis (at most half a cell; an
    argmax on the border or on a flat or convex stretch stays on its cell)."""
    n, k, _ = surfaces.shape
    flat = surfaces.reshape(n, -1).argmax(axis=1)
    u, v = flat // k, flat % k
    idx = np.arange(n)

    def vertex(lo, mid, hi, inside):
        curv = lo - 2 * mid + hi
        ok = inside & (curv < 0)
        return np.where(ok, np.clip(0.5 * (lo - hi) / np.where(ok, curv, -1.0), -0.5, 0.5), 0.0)

    ui, vi = np.clip(u, 1, k - 2), np.clip(v, 1, k - 2)
    du = vertex(surfaces[idx, ui - 1, v], surfaces[idx, u, v], surfaces[idx, ui + 1, v], (u > 0) & (u < k - 1))
    dv = vertex(surfaces[idx, u, vi - 1], surfaces[idx, u, v], surfaces[idx, u, vi + 1], (v > 0) & (v < k - 1))
    return u + du, v + dv


def track_peaks(surfaces: np.ndarray, distance: np.ndarray, track_m: float, chunk: int = 512
                ) -> tuple[np.ndarray, np.ndarray]:
    """The sub-cell peak (:func:`subcell_peaks`) of each frame's surface summed with those of the frames
    within ``track_m`` / 2 metres of track on either side: surfaces [F, k, k] in track order, distance [F]
    metres along the track (non-decreasing) -> (rows [F], columns [F]). ``track_m`` 0 leaves each frame
    alone. The window sums come from one running sum, ``chunk`` frames at a time."""
    if not track_m >= 0:
        raise ValueError(f"track_m must be >= 0 metres, got {track_m}")
    csum = np.zeros((len(surfaces) + 1, *surfaces.shape[1:]))
    np.cumsum(surfaces, axis=0, dtype=np.float64, out=csum[1:])
    lo = np.searchsorted(distance, distance - track_m / 2, side="left")
    hi = np.searchsorted(distance, distance + track_m / 2, side="right")
    parts = [subcell_peaks(csum[hi[a:a + chunk]] - csum[lo[a:a + chunk]]) for a in range(0, len(surfaces), chunk)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


@dataclass
class Placements:
    """The costly half of the alignment check (:func:`place_frames`): per drive, its placed frames'
    (frame, x, y, yaw, best NCC) rows and NCC surfaces [F, k, k] in frame order, the frames with too little
    structure and those skipped. :func:`summarise_alignment` turns it into a report, as often as wanted."""

    maptype: str
    grid: object  # agplace.baselines.geometric.Grid
    min_structure_m: float
    lidar_to_vehicle: str
    rows: dict[str, list]
    surfaces: dict[str, np.ndarray]
    low: dict[str, int]
    skipped: list[str]


def place_frames(out: Path | str, search_m: float = 8.0, maptype: str | None = None, downsample: int = 2,
                 every: int = 1, min_structure_m: float = 30.0, footprint_px: int | None = None,
                 lidar_to_vehicle="auto", batch: int = 64, progress: bool = True) -> Placements:
    """Each frame's NCC surface against its own tile (see :func:`alignment` for the arguments). Every placed
    frame's surface is kept: (2 x search / cell + 1)^2 float32, 28 KB at the defaults (zoom 20, +-8 m), so
    2.7 GB for 100,000 frames; ``every`` thins a long log."""
    from agplace.baselines.geometric import (
        GeometricParams,
        Grid,
        blur_raster,
        edge_image,
        ncc_surfaces,
        rasterise,
        resolve_lidar_to_vehicle,
    )
    from agplace.data.io import load_points, load_rgb
    from agplace.data.manifest import load_ag_dataset

    ds = load_ag_dataset(out, None, 0.0)
    meta_path = Path(out) / "meta.json"
    if maptype is None:
        maptype = next((m for m in ALIGN_PREFERRED if m in ds.maptypes), ds.maptypes[0])
    elif maptype not in ds.maptypes:
        raise ValueError(f"{meta_path}: no {maptype!r} tiles (it has {ds.maptypes})")
    try:
        mpp, size = float(ds.meta["metres_per_pixel"]), int(ds.meta["size_px"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{meta_path}: no metres_per_pixel / size_px, which the alignment check needs") from None
    params = GeometricParams(downsample=downsample, search_m=search_m)
    crop = min(size, int(footprint_px or ds.meta.get("recommended_crop_px") or size))
    grid = Grid.make(mpp, crop, size, params)
    by_seq: dict[str, list] = {}
    for f in ds.frames:
        by_seq.setdefault(f.seq, []).append(f)
    todo = [f for fs in by_seq.values() for f in sorted(fs, key=lambda f: f.frame)[::max(1, every)]]
    to_pose, placed = resolve_lidar_to_vehicle(lidar_to_vehicle, ds.meta.get("source_root"), todo)
    pl = Placements(maptype, grid, min_structure_m, placed, {s: [] for s in by_seq}, {}, dict.fromkeys(by_seq, 0),
                    [])
    surfaces: dict[str, list] = {s: [] for s in by_seq}
    bar = tqdm(total=len(todo), desc=f"alignment ({maptype})", disable=not progress, leave=False)
    for a in range(0, len(todo), batch):
        chunk, rasters, edges = [], [], []
        for i, f in enumerate(todo[a:a + batch], start=a):
            where = f"{f.seq}/{f.frame}"
            if f.lidar is None or not math.isfinite(f.yaw):
                pl.skipped.append(f"{where}: {'no LiDAR' if f.lidar is None else 'no heading (yaw)'}")
                continue
            mounting = to_pose[i] if isinstance(to_pose, list) else to_pose
            try:
                r = rasterise(load_points(f.lidar, f.lidar_format), f.yaw, grid, params, lidar_to_vehicle=mounting,
                              blur=False)
                if (r > 0).sum() * grid.cell < min_structure_m:
                    pl.low[f.seq] += 1
                    continue
                e = edge_image(load_rgb(f.tiles[maptype]), grid, params)
            except ValueError as ex:  # a missing or corrupt file, already reported by the file checks
                pl.skipped.append(f"{where}: {ex}")
                continue
            chunk.append(f)
            rasters.append(blur_raster(r, params))
            edges.append(e)
        bar.update(len(todo[a:a + batch]))
        if not chunk:
            continue
        surf = ncc_surfaces(np.stack(rasters), np.stack(edges), grid)
        best = surf.reshape(len(surf), -1).max(axis=1)
        for i, f in enumerate(chunk):
            pl.rows[f.seq].append((f.frame, f.xy[0], f.xy[1], f.yaw, float(best[i])))
            surfaces[f.seq].append(surf[i])
    bar.close()
    k = 2 * grid.search_cells + 1
    pl.surfaces = {s: np.stack(v) if v else np.zeros((0, k, k), np.float32) for s, v in surfaces.items()}
    return pl


def _check_summary(min_frames: int, track_m: float, shift_penalty: float) -> None:
    if min_frames < 1:
        raise ValueError(f"min_frames must be at least 1, got {min_frames}")
    if not track_m >= 0:
        raise ValueError(f"track_m must be >= 0 metres, got {track_m}")
    if not shift_penalty >= 0:
        raise ValueError(f"shift_penalty must be >= 0 (NCC per metre), got {shift_penalty}")


def summarise_alignment(pl: Placements, max_median_m: float = 2.0, min_frames: int = 10, track_m: float = TRACK_M,
                        shift_penalty: float = SHIFT_PENALTY) -> AlignmentReport:
    """The report of :func:`alignment` from the placements (see there for the arguments)."""
    _check_summary(min_frames, track_m, shift_penalty)
    g = pl.grid
    rep = AlignmentReport(pl.maptype, g.search_m, g.cell, g.footprint_m, max_median_m, pl.min_structure_m,
                          pl.lidar_to_vehicle, min_frames, float(track_m), float(shift_penalty),
                          skipped=list(pl.skipped))
    for seq, rows in pl.rows.items():
        if not rows:
            nan = float("nan")
            rep.sequences.append(SequenceAlignment(seq, 0, pl.low[seq], nan, nan, nan, nan, nan, (nan, nan), nan, 0,
                                                   False, judged=False))
            continue
        rep.sequences.append(_sequence(seq, rows, pl.surfaces[seq], pl.low[seq], g, track_m, min_frames,
                                       max_median_m, shift_penalty))
    return rep


def alignment(out: Path | str, search_m: float = 8.0, max_median_m: float = 2.0, maptype: str | None = None,
              downsample: int = 2, every: int = 1, min_structure_m: float = 30.0, footprint_px: int | None = None,
              lidar_to_vehicle="auto", batch: int = 64, progress: bool = True, min_frames: int = 10,
              track_m: float = TRACK_M, shift_penalty: float = SHIFT_PENALTY) -> AlignmentReport:
    """Per drive, how far each frame's LiDAR raster lies from its own tile: the best shift of
    :mod:`agplace.baselines.geometric`'s NCC search (up to ``search_m`` metres east and north), on the
    road map when the dataset has one (else satellite, or ``maptype``). A drive whose median offset exceeds
    ``max_median_m`` is flagged: its GNSS, its heading or its tiles are off.

    Frames whose raster has under ``min_structure_m`` metres of occupied cells (an open field, a park) have
    nothing to place and are counted as low-structure, not aligned. footprint_px: the raster's side in tile
    pixels (default: meta.json's recommended crop, else the whole tile); where the search reaches past the
    tile the edge image is zero. lidar_to_vehicle: where the LiDAR sits relative to the GNSS position
    (default: each sequence's calibration in meta.json, else a KITTI-360-layout source root's; see
    ``agplace.baselines.geometric.resolve_lidar_to_vehicle``). every: only every N-th frame of each drive.
    min_frames: a drive with fewer placed frames (with enough structure) is reported as not judged instead
    of flagged: a median of a handful of frames says more about those frames' streets than about the drive.
    track_m: each frame's offset is the peak of the NCC surfaces summed over the placed frames within this
    many metres of track around it (half before, half after; distances from the manifest's positions), 0
    for the frame alone: GNSS errors and misregistration vary over tens of seconds and hundreds of metres,
    a single frame's false peaks do not. shift_penalty: each frame's surface minus this many NCC per
    metre of shift before the sum, a prior for small offsets against a street's look-alike placements
    metres away (it pulls a true offset towards 0 by a little: see docs/datasets.md for the measured bias).
    """
    _check_summary(min_frames, track_m, shift_penalty)
    pl = place_frames(out, search_m, maptype, downsample, every, min_structure_m, footprint_px, lidar_to_vehicle,
                      batch, progress)
    return summarise_alignment(pl, max_median_m, min_frames, track_m, shift_penalty)


def _sequence(seq: str, rows: list, surf: np.ndarray, low: int, grid, track_m: float, min_frames: int,
              max_median_m: float, shift_penalty: float = 0.0) -> SequenceAlignment:
    """One drive's summary from its placed frames' (frame, x, y, yaw, score) rows and NCC surfaces
    [F, k, k], both in frame order."""
    frame, x, y, yaw, sc = (np.array(c) for c in zip(*rows))
    distance = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    k = surf.shape[-1]
    arg = surf.reshape(len(surf), -1).argmax(axis=1)
    raw = grid.shift_metres(arg // k, arg % k)
    prior = surf - grid.penalty(shift_penalty).numpy().astype(np.float32) if shift_penalty else surf
    shift = grid.shift_metres(*track_peaks(prior, distance, track_m))
    e, n = shift[:, 0], shift[:, 1]
    mag = np.hypot(e, n)
    along, across = e * np.cos(yaw) + n * np.sin(yaw), -e * np.sin(yaw) + n * np.cos(yaw)
    at_limit = int(((np.abs(raw).max(axis=1) >= grid.search_m - 1e-6) & (grid.search_cells > 0)).sum())
    cu, cv = subcell_peaks(surf.sum(axis=0, dtype=np.float64)[None])
    ce, cn = (float(c) for c in grid.shift_metres(cu[0], cv[0]))
    med = float(np.median(mag))
    judged = len(rows) >= min_frames
    offsets = [FrameOffset(seq, int(f), float(a), float(b), float(ra), float(rb), float(s))
               for f, a, b, (ra, rb), s in zip(frame, e, n, raw, sc)]
    return SequenceAlignment(seq, len(rows), low, med, float(np.percentile(mag, 90)), float(mag.mean()),
                             float(along.mean()), float(across.mean()), (ce, cn), float(sc.mean()), at_limit,
                             judged and med > max_median_m, judged, float(np.median(np.hypot(*raw.T))), offsets)
