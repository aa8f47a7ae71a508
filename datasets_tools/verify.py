"""``datasets_tools verify``: the dataset check (:func:`agplace.data.verify.verify`, re-exported) and
:func:`alignment` (``verify --alignment``), the check of the geometry: it places each frame's LiDAR scan
on its own tile with the shift search of ``agplace.baselines.geometric`` and reports, per drive, how far
off the tile's centre the scan fits (median, 90th percentile, along and across the track). On synthtown
(exact GNSS) the medians are 0; the 90th percentile also holds frames whose street looks the same a few
metres along (the search cannot tell) and is large with a wide search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from agplace.data.verify import VerifyReport as VerifyReport
from agplace.data.verify import verify as verify

# ------------------------------------------------------------------------------------------ alignment

ALIGN_PREFERRED = ("roadmap", "satellite")  # the road map's outlines are sharper than a photo's


@dataclass
class SequenceAlignment:
    """One drive. Over its frames with enough structure (``low_structure`` frames see too little above the
    ground to be placed): the magnitudes (metres) of the best shift between each frame's LiDAR raster and
    its own tile (median, 90th percentile, mean); the mean signed shift along and across the heading (a
    constant along-track offset is a LiDAR-to-GNSS lever arm left uncorrected); the consensus shift, the
    argmax of the NCC surfaces summed over the drive (east, north: a constant GNSS or tile bias, robust to
    single frames' false peaks); the mean NCC score; the frames whose best shift hit the search limit.
    ``judged``: whether enough frames were placed to judge the drive (``min_frames``); a drive not judged is
    never flagged, and the report says why."""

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
                f"{'along m':>7} {'across m':>8} {'consensus E,N m':>15} {'NCC':>5} {'at limit':>8}")
        lines = [f"alignment: LiDAR raster (points 1-6 m above the ground, north-up with the manifest's yaw) vs "
                 f"each frame's own {self.maptype} tile; shift search +-{self.search_m:.2f} m in {self.cell_m:.2f} m "
                 f"cells over a {self.footprint_m:.1f} m footprint; LiDAR offset: {self.lidar_to_vehicle}",
                 f"frames with under {self.min_structure_m:g} m of occupied cells are 'low' structure and left out; "
                 f"a drive is flagged when its median over at least {self.min_frames} placed frames exceeds "
                 f"{self.max_median_m:g} m", head, "-" * len(head)]
        for s in self.sequences:
            e, n = s.consensus_en
            lines.append(f"{s.seq:<28} {s.frames:>6} {s.low_structure:>4} {s.median_m:>8.2f} {s.p90_m:>6.2f} "
                         f"{s.mean_m:>6.2f} {s.along_m:>+7.2f} {s.across_m:>+8.2f} {f'{e:+.2f},{n:+.2f}':>15} "
                         f"{s.mean_score:>5.2f} {s.at_limit:>8}" + ("  FLAGGED" if s.flagged else "")
                         + ("" if s.judged else f"  too few frames to judge (under {self.min_frames})"))
        if self.skipped:
            lines.append(f"{len(self.skipped)} frames skipped (e.g. {self.skipped[0]})")
        return "\n".join(lines)


def alignment(out: Path | str, search_m: float = 8.0, max_median_m: float = 2.0, maptype: str | None = None,
              downsample: int = 2, every: int = 1, min_structure_m: float = 30.0, footprint_px: int | None = None,
              lidar_to_vehicle="auto", batch: int = 64, progress: bool = True,
              min_frames: int = 10) -> AlignmentReport:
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
    """
    if min_frames < 1:
        raise ValueError(f"min_frames must be at least 1, got {min_frames}")
    import numpy as np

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
    rep = AlignmentReport(maptype, grid.search_m, grid.cell, grid.footprint_m, max_median_m, min_structure_m, placed,
                          min_frames)
    k = 2 * grid.search_cells + 1
    found: dict[str, list] = {s: [] for s in by_seq}  # seq -> [(east, north, yaw, score)]
    total = {s: np.zeros((k, k)) for s in by_seq}  # summed NCC surfaces
    low = dict.fromkeys(by_seq, 0)
    bar = tqdm(total=len(todo), desc=f"alignment ({maptype})", disable=not progress, leave=False)
    for a in range(0, len(todo), batch):
        chunk, rasters, edges = [], [], []
        for i, f in enumerate(todo[a:a + batch], start=a):
            where = f"{f.seq}/{f.frame}"
            if f.lidar is None or not math.isfinite(f.yaw):
                rep.skipped.append(f"{where}: {'no LiDAR' if f.lidar is None else 'no heading (yaw)'}")
                continue
            mounting = to_pose[i] if isinstance(to_pose, list) else to_pose
            try:
                r = rasterise(load_points(f.lidar, f.lidar_format), f.yaw, grid, params, lidar_to_vehicle=mounting,
                              blur=False)
                if (r > 0).sum() * grid.cell < min_structure_m:
                    low[f.seq] += 1
                    continue
                e = edge_image(load_rgb(f.tiles[maptype]), grid, params)
            except ValueError as ex:  # a missing or corrupt file, already reported by the file checks
                rep.skipped.append(f"{where}: {ex}")
                continue
            chunk.append(f)
            rasters.append(blur_raster(r, params))
            edges.append(e)
        bar.update(len(todo[a:a + batch]))
        if not chunk:
            continue
        surf = ncc_surfaces(np.stack(rasters), np.stack(edges), grid)
        flat = surf.reshape(len(surf), -1)
        arg = flat.argmax(axis=1)
        shifts = grid.shift_metres(arg // k, arg % k)
        for i, f in enumerate(chunk):
            found[f.seq].append((float(shifts[i, 0]), float(shifts[i, 1]), f.yaw, float(flat[i, arg[i]])))
            total[f.seq] += surf[i]
    bar.close()
    for seq, rows in found.items():
        if not rows:
            nan = float("nan")
            rep.sequences.append(SequenceAlignment(seq, 0, low[seq], nan, nan, nan, nan, nan, (nan, nan), nan, 0,
                                                   False, judged=False))
            continue
        e, n, yaw, sc = np.array(rows).T
        mag = np.hypot(e, n)
        along, across = e * np.cos(yaw) + n * np.sin(yaw), -e * np.sin(yaw) + n * np.cos(yaw)
        at_limit = int(((np.maximum(np.abs(e), np.abs(n)) >= grid.search_m - 1e-6) & (grid.search_cells > 0)).sum())
        cu, cv = divmod(int(total[seq].argmax()), k)
        ce, cn = (float(x) for x in grid.shift_metres(cu, cv))
        med = float(np.median(mag))
        judged = len(rows) >= min_frames
        rep.sequences.append(SequenceAlignment(seq, len(rows), low[seq], med, float(np.percentile(mag, 90)),
                                               float(mag.mean()), float(along.mean()), float(across.mean()),
                                               (ce, cn), float(sc.mean()), at_limit, judged and med > max_median_m,
                                               judged))
    return rep
