"""Reading an aerial-ground (AG) dataset: ``meta.json`` + ``manifest.csv`` (docs/architecture.md section 2).

The columns are those of :mod:`agplace.common.schema`, the one definition that datasets_tools writes and
verifies against; a manifest without ``alt``, ``yaw``, ``image_format`` or ``lidar_format`` still loads
(the formats are then the old ones: an ordinary image, the scan layout its file name gives). Metric
positions are the manifest's UTM coordinates; positives are computed from them when a dataset is loaded
(thresholds are parameters), never read from files. A validation split is carved from the training frames
so that model selection never looks at the test split.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from agplace.common.camera import check_image_format
from agplace.common.lidar import parse_format
from agplace.common.paths import confined
from agplace.common.schema import (
    GRID_FILE,
    LIDAR_TO_VEHICLE_KEY,
    MANIFEST_COLUMNS,
    OPTIONAL_ON_LOAD,
    aerial_column,
    column_root,
    lidar_mountings,
)

REQUIRED_COLUMNS = tuple(c for c in MANIFEST_COLUMNS if c not in OPTIONAL_ON_LOAD)
SPLITS = ("train", "val", "test")
ZONE_GAP_M = 100_000.0
"""Frames in several UTM zones load only when each zone's frames lie this far from every other zone's."""
ZONE_OFFSET_M = 1.0e8
"""...and then each zone after the first (in sorted order) is moved this far east per place in that order."""
EARTH_RADIUS_M = 6_371_008.8


class DatasetError(ValueError):
    """A dataset that does not follow the AG contract; the message names the file and the problem."""


@dataclass(frozen=True)
class Frame:
    seq: str
    frame: int
    split: str  # train / val / test (val carved from train by :func:`carve_validation`)
    xy: tuple[float, float]  # UTM easting, northing in metres
    image: Path  # absolute
    lidar: Path | None  # absolute; None for a log without LiDAR
    tiles: dict[str, Path] = field(hash=False)  # maptype -> absolute tile path
    yaw: float = float("nan")  # heading in radians, ENU (0 = east, counter-clockwise); NaN when unknown
    line: int = 0  # its line in manifest.csv (0: not from a manifest), for error messages
    image_format: str = ""  # how the image is stored (agplace.common.camera; "": as it is shown)
    lidar_format: str = ""  # how the scan is stored (agplace.common.lidar; "": as its file name says)
    # [4, 4] LiDAR -> vehicle frame (x forward, y left, z up) as nested tuples, from meta.json's per-sequence
    # "lidar_to_vehicle" (nuScenes); None: the source root's calibration, if any, says it (KITTI-360)
    lidar_to_vehicle: tuple | None = None


@dataclass
class AGDataset:
    """An AG dataset on disk: its meta.json, its frames with absolute paths, and where its raw log is
    (``source_root``: the load's argument, else meta.json's, else the dataset folder; calibration lives there)."""

    root: Path
    meta: dict
    frames: list[Frame]
    source_root: Path

    @property
    def maptypes(self) -> list[str]:
        return list(self.meta["maptypes"])

    def split(self, name: str) -> list[Frame]:
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; choose one of {SPLITS}")
        return [f for f in self.frames if f.split == name]

    @staticmethod
    def xy(frames: list[Frame]) -> np.ndarray:
        """[N, 2] float64 metric positions."""
        return np.array([f.xy for f in frames], dtype=np.float64).reshape(-1, 2)


GAP = "gap"
"""The split of training frames left out beside the validation stretch (:func:`carve_validation` ``gap``)."""


def carve_validation(frames: list[Frame], val_ratio: float, gap: float = 0.0) -> list[Frame]:
    """Relabel, per sequence, the last ``val_ratio`` of the training frames (in frame order) as ``val``.

    ``gap`` (metres): the sequence's other training frames within that distance of one of its validation
    frames are left out (split ``gap``, in no loader), so that no validation place was driven just before in
    the same direction. The test split (the end of each drive) borders validation frames, not training ones:
    without the gap the first ~25 m of each validation stretch are places the training frames next to them
    saw from the same direction, a kind of place the test split does not hold (docs/training.md, "What the
    validation split holds"). Other sequences' frames stay: their revisits are in the test split too. A
    drive whose every training frame lies that near its validation frames keeps them (with a warning)."""
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must lie in [0, 1), got {val_ratio}")
    if not gap >= 0.0:
        raise ValueError(f"the validation gap must be >= 0 metres, got {gap}")
    by_seq: dict[str, list[Frame]] = {}
    for f in frames:
        if f.split == "train":
            by_seq.setdefault(f.seq, []).append(f)
    to_val, to_gap = set(), set()
    for fs in by_seq.values():
        fs.sort(key=lambda f: f.frame)
        n_val = int(math.ceil(len(fs) * val_ratio)) if val_ratio > 0 else 0
        val, train = fs[len(fs) - n_val:], fs[:len(fs) - n_val]
        to_val.update((f.seq, f.frame) for f in val)
        if gap > 0 and val and train:
            dist = cKDTree(np.array([f.xy for f in val])).query(np.array([f.xy for f in train]))[0]
            near = [(f.seq, f.frame) for f, d in zip(train, dist) if d <= gap]
            if len(near) < len(train):
                to_gap.update(near)
            else:  # a drive too short for the gap keeps its training frames rather than lose them all
                warnings.warn(f"drive {train[0].seq}: every training frame lies within the validation gap of "
                              f"{gap:g} m; the gap is not applied to it", stacklevel=2)
    return [dataclasses.replace(f, split="val") if (f.seq, f.frame) in to_val
            else dataclasses.replace(f, split=GAP) if (f.seq, f.frame) in to_gap else f for f in frames]


def _inside(table: Path, line: int, root: Path, rel: str, column: str) -> Path:
    """``root / rel`` for a table's path cell, or a DatasetError naming the table, the line and the column
    when the path is absolute or leaves its root (:func:`agplace.common.paths.confined`)."""
    try:
        return confined(root, rel)
    except ValueError as e:
        raise DatasetError(f"{table}:{line}: {column} path {e}: every path of a dataset stays inside its folder "
                           "(tiles) or the raw log's (sensor files)") from None


def load_ag_dataset(root: Path | str, maptypes: list[str] | None = None, val_ratio: float = 0.1,
                    source_root: Path | str | None = None, val_gap: float = 0.0) -> AGDataset:
    """Read ``root``'s meta.json and manifest.csv; raw paths resolve against meta's source root (or
    ``source_root`` when the raw data has moved); the validation split as :func:`carve_validation` makes it."""
    root = Path(root)
    meta_path, man_path = root / "meta.json", root / "manifest.csv"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{meta_path}: missing (is {root} an AG dataset built by datasets_tools?)") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{meta_path}: not valid JSON ({e})") from None
    available = list(meta.get("maptypes", []))
    maptypes = list(maptypes) if maptypes else available
    absent = [m for m in maptypes if m not in available]
    if absent:
        raise DatasetError(f"{meta_path}: map type(s) {absent} not in this dataset (it has {available})")
    try:
        mountings = lidar_mountings(meta)
    except ValueError as e:
        raise DatasetError(f"{meta_path}: {e}") from None
    src = Path(source_root) if source_root else Path(meta.get("source_root", root))
    # paths of ground files the build made (meta.json "derived": nuScenes-AG's panoramas) are the dataset's
    image_root, lidar_root = (column_root(meta, c, root, src) for c in ("image", "lidar"))
    if not man_path.is_file():
        raise DatasetError(f"{man_path}: missing")
    with man_path.open(newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        missing = [c for c in (*REQUIRED_COLUMNS, *(aerial_column(m) for m in maptypes)) if c not in cols]
        if missing:
            raise DatasetError(f"{man_path}: columns missing: {', '.join(missing)}")
        frames = []
        seen: dict[tuple[str, int], int] = {}
        zones = set()
        frame_zones, lat, lon = [], [], []
        for line, r in enumerate(reader, start=2):
            zones.add(r["utm_zone"])
            frame_zones.append(r["utm_zone"])
            lat.append(r["lat"])  # parsed only when there are several zones (the check reports bad ones)
            lon.append(r["lon"])
            try:
                xy = (float(r["utm_e"]), float(r["utm_n"]))
                frame = int(r["frame"])
                yaw = float(r["yaw"]) if r.get("yaw", "") not in ("", None) else float("nan")
            except ValueError as e:
                raise DatasetError(f"{man_path}:{line}: bad number ({e})") from None
            if not all(math.isfinite(v) for v in xy):
                raise DatasetError(f"{man_path}:{line}: non-finite UTM position {xy}")
            if r["split"] not in ("train", "test"):
                raise DatasetError(f"{man_path}:{line}: split {r['split']!r} is neither train nor test")
            image_format, lidar_format = (r.get("image_format") or "").strip(), (r.get("lidar_format") or "").strip()
            try:
                check_image_format(image_format)
                if lidar_format:
                    parse_format(lidar_format)
            except ValueError as e:
                raise DatasetError(f"{man_path}:{line}: {e}") from None
            if mountings and r["seq"] not in mountings:
                raise DatasetError(f"{man_path}:{line}: sequence {r['seq']!r} has no LiDAR mounting in "
                                   f"{meta_path}'s {LIDAR_TO_VEHICLE_KEY!r}")
            first = seen.setdefault((r["seq"], frame), line)
            if first != line:
                raise DatasetError(f"{man_path}:{line}: frame {r['seq']}/{frame} again (first on line {first}): a "
                                   "duplicated row would count the place twice")
            inside = partial(_inside, man_path, line)
            frames.append(Frame(r["seq"], frame, r["split"], xy, inside(image_root, r["image"], "image"),
                                inside(lidar_root, r["lidar"], "lidar") if r["lidar"] else None,
                                {m: inside(root, r[aerial_column(m)], aerial_column(m)) for m in maptypes}, yaw,
                                line, image_format, lidar_format, mountings.get(r["seq"])))
    if not frames:
        raise DatasetError(f"{man_path}: no frames")
    if len(zones) > 1:
        try:
            lat, lon = [float(v) for v in lat], [float(v) for v in lon]
        except ValueError as e:
            raise DatasetError(f"{man_path}: bad lat/lon ({e}); run `datasets_tools verify` on it") from None
        offsets = zone_offsets(frame_zones, lat, lon, man_path)
        frames = [dataclasses.replace(f, xy=(f.xy[0] + offsets[z], f.xy[1])) for f, z in zip(frames, frame_zones)]
    meta = dict(meta, maptypes=maptypes)
    return AGDataset(root, meta, carve_validation(frames, val_ratio, val_gap), src)


def zone_offsets(zones: list[str], lat: list[float], lon: list[float], where: Path | str) -> dict[str, float]:
    """Eastings to add per UTM zone so that frames of several zones share one metric plane without meeting.

    A dataset spanning continents (nuScenes: Boston and Singapore) has one zone per region
    (``datasets_tools.readers._common``); metres are only meaningful within a zone. Each zone keeps its own
    coordinates, moved :data:`ZONE_OFFSET_M` east per place in the sorted zone names, so every distance within a
    zone is unchanged and every distance across zones exceeds thousands of kilometres (never a positive,
    always a negative). Refused (:class:`DatasetError`) when two zones' frames come within
    :data:`ZONE_GAP_M` of each other (neighbouring zones of one drive: their metres must be one zone's)."""
    names = sorted(set(zones))
    if len(names) < 2:
        return dict.fromkeys(names, 0.0)
    la, lo = np.radians(np.asarray(lat, np.float64)), np.radians(np.asarray(lon, np.float64))
    unit = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], 1)
    z = np.asarray(zones)
    centre, radius = {}, {}
    for name in names:
        u = unit[z == name]
        c = u.mean(0)
        c /= np.linalg.norm(c)
        centre[name] = c
        radius[name] = float(np.arccos(np.clip(u @ c, -1.0, 1.0)).max()) * EARTH_RADIUS_M
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            gap = float(np.arccos(np.clip(centre[a] @ centre[b], -1.0, 1.0))) * EARTH_RADIUS_M - radius[a] - radius[b]
            if gap < ZONE_GAP_M:
                raise DatasetError(f"{where}: frames in UTM zones {a} and {b} come within {max(gap, 0) / 1000:.0f} km "
                                   f"of each other (less than {ZONE_GAP_M / 1000:.0f} km): metric positives need "
                                   "them in one zone")
    return {name: k * ZONE_OFFSET_M for k, name in enumerate(names)}


@dataclass(frozen=True)
class GridTile:
    """One entry of the deployment-style grid database (``aerial_grid.csv``): a position, its tiles."""

    id: str
    xy: tuple[float, float]  # UTM easting, northing in metres
    tiles: dict[str, Path] = field(hash=False)  # maptype -> absolute tile path
    line: int = 0  # its line in aerial_grid.csv, for error messages
    shift: tuple[int, int] = (0, 0)
    """(right, down) tile pixels from the stored tile's centre to where the entry's crop is centred (a road
    grid's entry moved onto the road, :mod:`agplace.data.road_grid`); ``xy`` is that place."""


def tile_shift(item) -> tuple[int, int]:
    """The crop shift of a database entry: a grid tile's own, (0, 0) for a frame's tile."""
    return item.shift if isinstance(item, GridTile) else (0, 0)


def load_grid(dataset: AGDataset, maptypes: list[str] | None = None) -> list[GridTile]:
    """The grid database of ``dataset`` (meta.json ``grid``), for ``maptypes`` (default: its selected map
    types): the points that have a tile of each (a point whose tile the build could not fetch, e.g. past the
    edge of a local pyramid, has an empty tile column and is left out).

    Raises :class:`DatasetError` naming the file when the dataset was built without ``--grid`` or the grid
    file lacks a map type's column."""
    grid = dataset.meta.get("grid")
    meta_path = dataset.root / "meta.json"
    if not grid:
        raise DatasetError(f"{meta_path}: this dataset has no grid database (rebuild it with "
                           "`datasets_tools build ... --grid STRIDE_M`)")
    path = dataset.root / grid.get("file", GRID_FILE)
    if not path.is_file():
        raise DatasetError(f"{path}: grid file missing (named by {meta_path})")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        types = list(maptypes or dataset.maptypes)
        need = ("id", "utm_e", "utm_n", *(aerial_column(m) for m in types))
        missing = [c for c in need if c not in cols]
        if missing:
            raise DatasetError(f"{path}: columns missing: {', '.join(missing)}")
        out = []
        for line, r in enumerate(reader, start=2):
            try:
                xy = (float(r["utm_e"]), float(r["utm_n"]))
            except ValueError as e:
                raise DatasetError(f"{path}:{line}: bad number ({e})") from None
            if any(not (r[aerial_column(m)] or "").strip() for m in types):
                continue  # the build could not fetch this point's tile (its report lists it): not in the database
            tiles = {m: _inside(path, line, dataset.root, r[aerial_column(m)], aerial_column(m)) for m in types}
            out.append(GridTile(r["id"], xy, tiles, line))
    if not out:
        raise DatasetError(f"{path}: no grid points with tiles of every map type {types}")
    return out


def grid_negative_points(grid: list[GridTile], held_out: list, margin: float) -> list[GridTile]:
    """The grid points farther than ``margin`` metres from every frame of ``held_out`` (the validation and
    test frames): grid tiles a training run may use as negatives without seeing a tile of the places it is
    judged on. Keeps the grid's order."""
    if not grid or not held_out:
        return list(grid)
    dist = cKDTree(np.array([f.xy for f in held_out], np.float64)).query(np.array([t.xy for t in grid]))[0]
    return [t for t, d in zip(grid, dist) if d > margin]
